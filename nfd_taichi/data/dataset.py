"""HDF5 transition dataset: an append-only, crash-safe writer and a validating reader.

Layout (docs/CONTRACT.md): chunked along axis 0, ``s_t``/``s_t1`` float32 ``[N, H, W]``,
``x_t``/``x_t1`` float32 ``[N, 3]``, ``episode``/``push`` int64 ``[N]``, ``step`` int32
``[N]``, ``objects_t``/``objects_t1`` float32 ``[N, K, 3]`` (every object's x, y, yaw before
and after the step); root attribute ``meta`` (JSON).

Crash safety: the writer runs in HDF5's single-writer/multiple-reader mode, whose ordered
metadata writes keep the file readable if the process dies; each finished episode is then
recorded in ``episodes_done`` (episode id, end row, pushes kept, pushes dropped) *after* its
rows are flushed. On resume the file is rebuilt with every array cut back to the last
recorded end row, so a killed run loses at most the episode in flight.
"""

from __future__ import annotations

import contextlib
import json
import os

import h5py
import numpy as np

from ..grid import Grid

FIELD_CHUNK = 32  # rows per chunk of the [N, H, W] arrays (~0.5 MB raw at 64²)
ROW_CHUNK = 1024
ARRAY_NAMES = (
    "s_t", "s_t1", "x_t", "x_t1", "episode", "push", "step", "objects_t", "objects_t1"
)  # fmt: skip
DONE_COLUMNS = ("episode", "end_row", "pushes_kept", "pushes_dropped")
# arrays only some files hold: ``physics [N, P]`` float32, each row's drawn scene physics
# (``data.physics.PHYSICS_COLUMNS``, named in ``meta["physics"]["columns"]``), and
# ``obstacle [N, H, W]`` uint8, the obstacle mask of each row's scene (data with obstacles)
OPTIONAL_ARRAYS = ("physics", "obstacle")


@contextlib.contextmanager
def _removed_on_error(tmp: str):
    """Delete the temp file ``tmp`` if the block writing it fails, then re-raise."""
    try:
        yield
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _specs(shape: tuple[int, int], k: int) -> dict[str, tuple[tuple[int, ...], type, int]]:
    """name -> (row shape, dtype, chunk rows), for fields of ``shape`` (H, W)."""
    return {
        "s_t": (tuple(shape), np.float32, FIELD_CHUNK),
        "s_t1": (tuple(shape), np.float32, FIELD_CHUNK),
        "x_t": ((3,), np.float32, ROW_CHUNK),
        "x_t1": ((3,), np.float32, ROW_CHUNK),
        "episode": ((), np.int64, ROW_CHUNK),
        "push": ((), np.int64, ROW_CHUNK),
        "step": ((), np.int32, ROW_CHUNK),
        "objects_t": ((k, 3), np.float32, FIELD_CHUNK),
        "objects_t1": ((k, 3), np.float32, FIELD_CHUNK),
    }


class EpisodeWriter:
    """Appends whole episodes of the arrays ``specs`` names (name -> (row shape, dtype, chunk
    rows); rows of two or more axes gzipped) to ``path``; ``resume=True`` continues a file a
    killed run left. One mechanism for every episode file (transitions, expert pushes)."""

    def __init__(self, path: str, meta: dict, specs: dict, resume: bool = False) -> None:
        self.path = path
        self.specs = dict(specs)
        if resume and os.path.exists(path):
            self._open_existing(meta)
        else:
            self._create(meta)
        self.f.swmr_mode = True

    def _create(self, meta: dict) -> None:
        tmp = self.path + ".tmp"
        with _removed_on_error(tmp), h5py.File(tmp, "w", libver="latest") as f:
            f.attrs["meta"] = json.dumps(meta, sort_keys=True)
            for name, (shape, dtype, chunk) in self.specs.items():
                big = len(shape) >= 2
                f.create_dataset(  # an empty axis (no objects recorded) chunks as one
                    name,
                    shape=(0, *shape),
                    maxshape=(None, *(d or None for d in shape)),
                    dtype=dtype,
                    chunks=(chunk, *(d or 1 for d in shape)),
                    compression="gzip" if big else None,
                    compression_opts=4 if big else None,
                    shuffle=big,
                )
            f.create_dataset(
                "episodes_done", shape=(0, len(DONE_COLUMNS)), maxshape=(None, len(DONE_COLUMNS)),
                dtype=np.int64, chunks=(256, len(DONE_COLUMNS)),
            )  # fmt: skip
        os.replace(tmp, self.path)
        self.f = h5py.File(self.path, "r+", libver="latest")

    def _open_existing(self, meta: dict) -> None:
        """Rebuild the file from its completed episodes. A killed SWMR writer leaves the
        file marked as open for writing, so it is read as an SWMR reader and its committed
        rows are copied (chunks as stored) into a fresh file that replaces it."""
        try:
            src = h5py.File(self.path, "r", libver="latest", swmr=True)
        except OSError as e:
            raise ValueError(f"cannot resume {self.path}: not a readable HDF5 file ({e})") from e
        tmp = self.path + ".tmp"
        with src:
            old = json.loads(src.attrs["meta"])
            mine = {k: v for k, v in meta.items() if k != "workers"}
            theirs = {k: v for k, v in old.items() if k != "workers"}
            if mine != theirs:
                diff = sorted(
                    k for k in mine.keys() | theirs.keys() if mine.get(k) != theirs.get(k)
                )
                raise ValueError(
                    f"cannot resume {self.path}: it was written with different settings ({diff})"
                )
            done = src["episodes_done"][...]
            end = int(done[-1, 1]) if len(done) else 0
            with _removed_on_error(tmp), h5py.File(tmp, "w", libver="latest") as dst:
                for key, value in src.attrs.items():
                    dst.attrs[key] = value
                for name in (*self.specs, "episodes_done"):
                    src.copy(src[name], dst, name=name)
                for name in self.specs:
                    if dst[name].shape[0] < end:
                        raise ValueError(f"cannot resume {self.path}: {name} lost committed rows")
                    dst[name].resize(end, axis=0)  # drop the rows of an episode in flight
        os.replace(tmp, self.path)
        self.f = h5py.File(self.path, "r+", libver="latest")

    @property
    def rows(self) -> int:
        return int(self.f["episodes_done"][-1, 1]) if len(self.f["episodes_done"]) else 0

    @property
    def next_episode(self) -> int:
        done = self.f["episodes_done"]
        return int(done[-1, 0]) + 1 if len(done) else 0

    def done_table(self) -> np.ndarray:
        return self.f["episodes_done"][...]

    def append_episode(
        self, episode: int, arrays: dict[str, np.ndarray], pushes_kept: int, pushes_dropped: int
    ) -> None:
        """Write one episode's rows (possibly none), flush, then mark the episode done."""
        start = self.rows
        m = len(next(iter(arrays.values()))) if arrays else 0
        if m:
            for name in self.specs:
                shape, dtype, _ = self.specs[name]
                a = np.asarray(arrays[name], dtype=dtype)
                if a.shape != (m, *shape):
                    raise ValueError(f"{name} must have shape {(m, *shape)}, got {a.shape}")
                ds = self.f[name]
                ds.resize(start + m, axis=0)
                ds[start:] = a
                ds.flush()
        done = self.f["episodes_done"]
        e = len(done)
        done.resize(e + 1, axis=0)
        done[e] = (episode, start + m, pushes_kept, pushes_dropped)
        done.flush()

    def finish(self, stats: dict) -> None:
        """Close and record run statistics (needs a normal, non-SWMR reopen)."""
        self.f.close()
        with h5py.File(self.path, "r+") as f:
            f.attrs["stats"] = json.dumps(stats, sort_keys=True)

    def close(self) -> None:
        if self.f.id.valid:
            self.f.close()


class TransitionWriter(EpisodeWriter):
    """Appends whole episodes of transitions (``ARRAY_NAMES``) to ``path``."""

    def __init__(self, path: str, meta: dict, resume: bool = False) -> None:
        grid = Grid.from_dict(meta["grid"])
        k = int(meta["objects"]["num_objects"])
        specs = _specs(grid.shape, k)
        if "physics" in meta:
            specs["physics"] = ((len(meta["physics"]["columns"]),), np.float32, ROW_CHUNK)
        if has_obstacles(meta):
            specs["obstacle"] = (tuple(grid.shape), np.uint8, FIELD_CHUNK)
        super().__init__(path, meta, specs, resume)


def has_obstacles(meta: dict) -> bool:
    """Whether a transition file's episodes place obstacles (rows hold ``obstacle``)."""
    return float(meta.get("pushes", {}).get("obstacle_fraction", 0.0)) > 0


def check_episode_file(path: str, names, kind: str) -> tuple[dict, dict | None, int]:
    """``(meta, stats or None, rows)`` of an ``EpisodeWriter`` file holding arrays ``names``;
    ``ValueError`` where it is unreadable, truncated (arrays of different lengths, rows past
    the last completed episode) or lacks an array; a missing, non-HDF5 or foreign HDF5 file
    gets one line saying which."""
    if not os.path.isfile(path):
        raise ValueError(f"{path} is not a readable {kind} dataset: no such file")
    if not h5py.is_hdf5(path):
        raise ValueError(f"{path} is not a readable {kind} dataset: not an HDF5 file")
    try:
        with h5py.File(path, "r") as f:
            if "meta" not in f.attrs or "episodes_done" not in f:
                raise ValueError(
                    f"{path} is not a readable {kind} dataset: an HDF5 file, but not one "
                    "generate_data.py wrote (no meta, no episodes_done)"
                )
            meta = json.loads(f.attrs["meta"])
            missing = [name for name in names if name not in f]
            if missing:
                raise ValueError(
                    f"{path} lacks the arrays {missing} of a {kind} dataset; regenerate it "
                    "with scripts/generate_data.py (the same seed gives the same data)"
                )
            lengths = {name: f[name].shape[0] for name in names}
            done = f["episodes_done"][...]
            stats = json.loads(f.attrs["stats"]) if "stats" in f.attrs else None
    except (OSError, KeyError, json.JSONDecodeError) as e:
        raise ValueError(f"{path} is not a readable {kind} dataset: {e}") from e
    if len(set(lengths.values())) != 1:
        raise ValueError(f"{path} is truncated: arrays have different lengths {lengths}")
    n = next(iter(lengths.values()))
    end = int(done[-1, 1]) if len(done) else 0
    if end != n:
        raise ValueError(f"{path} is truncated: {n} rows but completed episodes end at row {end}")
    return meta, stats, n


def split_episodes(
    episode: np.ndarray, val_fraction: float, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Row indices ``(train, val)`` of rows labelled ``episode [N]``: whole episodes go to one
    side, chosen at random (at least one each way where there are two or more)."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    episodes = np.unique(episode)
    rng = np.random.default_rng(seed)
    n_val = int(round(val_fraction * len(episodes)))
    if val_fraction > 0 and len(episodes) > 1:
        n_val = min(max(n_val, 1), len(episodes) - 1)
    val_eps = rng.choice(episodes, size=n_val, replace=False)
    is_val = np.isin(episode, val_eps)
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


class TransitionDataset:
    """Reads a transition file and checks it is whole (ValueError if truncated or corrupt).

    Arrays load on first access (``ds.s_t``, ``ds["x_t"]``) and are cached; one holding NaN
    or inf raises ValueError then."""

    def __init__(self, path: str) -> None:
        self.path = path
        self.meta, self.stats, self.n = check_episode_file(path, ARRAY_NAMES, "transition")
        self.names = ARRAY_NAMES + (("physics",) if "physics" in self.meta else ()) + (
            ("obstacle",) if has_obstacles(self.meta) else ()
        )
        if self.names != ARRAY_NAMES:
            check_episode_file(path, self.names, "transition")  # every array whole
        self.grid = Grid.from_dict(self.meta["grid"])
        self._cache: dict[str, np.ndarray] = {}
        try:
            self.episode  # noqa: B018 (reads every chunk of one array: catches bad data early)
        except OSError as e:
            raise ValueError(f"{path} is corrupt: {e}") from e

    def __len__(self) -> int:
        return self.n

    @property
    def pusher(self) -> dict:
        """The pusher the data was made with: ``{"length", "thickness"}`` in metres, plus
        ``waypoint_spacing`` where recorded (the defaults for files that predate them)."""
        recorded = self.meta.get("pusher", {}) if isinstance(self.meta, dict) else {}
        return {
            **recorded,
            "length": float(recorded.get("length", 0.05)),
            "thickness": float(recorded.get("thickness", 0.01)),
        }

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self.names:
            raise KeyError(f"no array {name!r} in {self.path}; arrays are {self.names}")
        if name not in self._cache:
            try:
                with h5py.File(self.path, "r") as f:
                    a = f[name][...]
            except OSError as e:
                raise ValueError(f"{self.path} is corrupt: cannot read {name}: {e}") from e
            # a float64 sum is finite exactly when every float32 value is
            if a.dtype.kind == "f" and not np.isfinite(a.sum(dtype=np.float64)):
                bad = np.flatnonzero(~np.isfinite(a.reshape(len(a), -1)).all(1))
                raise ValueError(
                    f"{self.path} is corrupt: {name} has NaN or inf in {len(bad)} rows "
                    f"(first {bad[:5].tolist()})"
                )
            self._cache[name] = a
        return self._cache[name]

    def __getattr__(self, name: str) -> np.ndarray:
        if name in ARRAY_NAMES + OPTIONAL_ARRAYS:
            return self[name]
        raise AttributeError(name)

    @property
    def records_objects(self) -> bool:
        """Whether rows hold the object poses (not where each episode draws its scene)."""
        return int(self.meta["objects"]["num_objects"]) > 0

    def split_by_episode(
        self, val_fraction: float, seed: int = 0, rows: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Row indices ``(train, val)``; whole episodes go to one side, chosen at random.

        ``rows``: split only the file's first ``rows`` rows (whole episodes), as the split of
        a file that ended there — a model trained before the file was extended keeps its split.
        """
        episode = self.episode
        if rows is not None:
            if not 0 < rows <= self.n or (rows < self.n and episode[rows] == episode[rows - 1]):
                raise ValueError(f"rows={rows} must end an episode within the {self.n} rows")
            episode = episode[:rows]
        return split_episodes(episode, val_fraction, seed)

    def pushes(self, indices: np.ndarray | None = None) -> list[np.ndarray]:
        """Row indices of each push (restricted to ``indices``), each ordered by step."""
        rows = np.arange(self.n) if indices is None else np.asarray(indices, dtype=np.int64)
        push, step = self.push[rows], self.step[rows]
        order = np.lexsort((step, push))
        rows, push = rows[order], push[order]
        cuts = np.flatnonzero(np.diff(push)) + 1
        return [r for r in np.split(rows, cuts) if len(r)]
