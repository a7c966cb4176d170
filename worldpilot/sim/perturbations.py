"""placeholder"""
def randomize_visual(model, ids, rng, pose):
    return pose
class Perturbation:
    def __init__(self, *a, **k): self.active=False
