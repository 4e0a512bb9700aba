"""The rig's end of the micro-ROS UART: an XRCE agent on a serial port and what the shell
commands call. It runs firmware_ref.xrce's Agent core; it knows nothing of the firmware."""
