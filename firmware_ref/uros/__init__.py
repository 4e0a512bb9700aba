"""The firmware's micro-ROS channel: the "esp32_node" over an XRCE client session on UART1.

node (topics, /cmd_vel, safety services), transport (the byte hook to the UART). It knows
the Firmware API and firmware_ref.xrce; nothing of the rig or the emulator.
"""
