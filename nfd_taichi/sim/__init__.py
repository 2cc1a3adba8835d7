"""PyBullet ground truth: the pile's bodies (``bodies``), the top-down density-field camera
(``camera``), the perspective RGB-D camera (``rgbd_camera``) and the push environment
(``env``). The model side never imports this."""

from .env import EnvConfig, PileEnv

__all__ = ["EnvConfig", "PileEnv"]
