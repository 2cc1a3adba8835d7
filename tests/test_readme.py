"""The README's tour runs as written (real pybullet scene, shipped model)."""

from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_tour_runs_and_its_push_lowers_the_cost(python_blocks):
    code, _ = python_blocks(README)
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    assert tuple(scope["r"].shape) == (1, 64, 64)
    assert tuple(scope["plan"].waypoints.shape) in ((9, 3), (4, 3))  # a long or a short push
    gather_cost, s0, s_pred, goal = (scope[k] for k in ("gather_cost", "s0", "s_pred", "G"))
    assert float(gather_cost(s_pred, goal)) < float(gather_cost(s0, goal))  # predicted progress
    assert scope["info"]["normalized_cost"] < 1.0  # and real progress in pybullet
    scope["env"].close()


def test_gymnasium_lines_run(python_blocks):
    _, code = python_blocks(README)
    lines = [line for line in code.strip().splitlines() if not line.startswith("#")]
    assert len(lines) == 3  # three lines of code, and a comment on what they return
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    assert scope["obs"].shape == (3, 64, 64) and scope["env"].spec.id == "nfd_taichi/PileGather-v0"
    assert scope["info"]["pushes"] == 1 and isinstance(scope["reward"], float)
    scope["env"].close()
