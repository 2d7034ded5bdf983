"""The inference engine on lerobot's pi0.5: preparation, the prefix pass, the Euler loop, RTC."""
