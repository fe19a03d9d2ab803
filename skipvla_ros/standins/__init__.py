"""Stand-ins for the real thing, used where no robot is attached: the PyBullet YAM arm and the scripted
sim expert. Nothing measured on them is a result of the real arm or of a real VLA."""
