"""Session logic without a network: pairing the two units' blocks (``sync``), the
processing chain from channel data to localizations (``pipeline``), and a simulated
session's rendered physics (``simulation``)."""
