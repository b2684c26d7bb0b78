"""Models: policies (torso + head), value functions and their fitters, the actor."""
