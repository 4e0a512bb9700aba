"""The sans-I/O DDS-XRCE core shared by the firmware's micro-ROS client and the rig's agent.

framing (serial frames), cdr (XCDR1), messages (submessage codecs), streams (best effort /
reliable), session (ClientSession, Agent), types (ROS 2 message layouts). No I/O, no clock.
"""
