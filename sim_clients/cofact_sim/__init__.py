"""Simulator clients of cofact-serve (LIBERO on robosuite)."""
