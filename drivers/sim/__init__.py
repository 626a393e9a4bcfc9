"""The physics simulator: scenes, probe motion, bubble dynamics, echoes, the rendered-session
cache, and the simulated backend that plays a rendering through the device model."""
