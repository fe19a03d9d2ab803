"""Training the target scorer from demonstrations (paper Sec. Training the Hybrid Architecture):

``skipvla record`` (demonstrations of the scripted sim expert as a LeRobotDataset) -> ``skipvla label``
(targets at gripper events, boxes from the detector core) -> ``skipvla train-scorer`` (frozen VL tokens
of a lerobot policy, cross-entropy of Eq. 12 plus an auxiliary loss). ``dataset`` is the schema all
three share; a user's own LeRobotDataset with that schema goes through the same steps.
"""
