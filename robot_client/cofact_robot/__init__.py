"""Any lerobot Robot on the client runtime's robot loop: `cofact-client robot --robot.type=TYPE ...` (lerobot's own
types and the installed plugins), through the same loop, safety filter and report as the PiPer's own client.
Imports lerobot only when that command runs."""
