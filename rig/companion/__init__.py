"""The companion computer's job on a bench without ROS 2: the rig's micro-ROS agent on the
board's UART plus a rosbridge v2.0 WebSocket server (docs/companion.md)."""
