"""Checkpoints: loading and verifying, key maps, the prompt tokenizer, the makers; the bundled ones as data. The top
room: it imports lerobot_type, the engine and the method, and none of them imports it."""
