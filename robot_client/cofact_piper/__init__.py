"""AgileX PiPer client of cofact-serve: two RealSense cameras, a safety layer, a 10 Hz control loop.

Imports no torch and no lerobot: it runs on a small robot-side computer.
"""
