"""Hardware: the serial protocol and the virtual servo drive that speaks it."""
