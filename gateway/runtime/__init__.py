"""The gateway at run time: the car config, the Gateway that wires drivers to sinks, the
twin sink and the log-line channel. Imports the layers below it, drivers and twin_runtime."""
