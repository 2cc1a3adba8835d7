"""PyBullet ground truth: the pile scene, its top-down density-field camera, the push
environment and its metrics. Imports pybullet; the model side never imports this."""
