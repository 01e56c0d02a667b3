"""SAI Console server: the bus protocol, the MuJoCo backend, and (next) the console."""
