"""A ULA-OP 256 unit as the host sees it: the driver interface every backend implements, the
settings it is configured with, the safety limits, the device model and the trigger line."""
