"""Reads a downloaded release's LeRobot v3 export as a policy sees it.

Each control step (one row of ``lerobot/data``) pairs the camera frame of that step, resized
to the policy's input size with the same nearest-neighbour rule the portal's worker uses, the
7 joint positions, and the recorded command (7 joint targets + gripper). Splits come from the
export's ``portal/split`` column, which the release froze.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
import pyarrow.parquet as pq


def resize_indices(src: int, dst: int) -> np.ndarray:
    """Source index of each destination pixel: ``floor(i * src / dst)``, as the worker does."""
    return np.minimum((np.arange(dst) * src) // dst, src - 1)


def resize_nearest(frame: np.ndarray, width: int, height: int) -> np.ndarray:
    ys = resize_indices(frame.shape[0], height)
    xs = resize_indices(frame.shape[1], width)
    return frame[ys][:, xs]


def mcap_frames(path: Path, camera: str, width: int, height: int) -> np.ndarray:
    """(commands, height, width, 3): for each ``/robot/command`` of the MCAP recording at
    ``path``, the newest ``camera`` frame (JPEG, as recorded) at or before it, resized."""
    import base64

    import av
    from mcap.reader import make_reader

    topic = f"/camera/{camera}/rgb"
    codec = av.CodecContext.create("mjpeg", "r")
    frames: list[tuple[int, np.ndarray]] = []
    commands: list[int] = []
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(topics=[topic, "/robot/command"]):
            if channel.topic == topic:
                body = json.loads(message.data)
                if body.get("format") != "jpeg":
                    raise ValueError(f"{path.name}: camera frames are {body.get('format')}, not jpeg")
                image = codec.decode(av.Packet(base64.b64decode(body["data"])))[0].to_ndarray(format="rgb24")
                frames.append((message.log_time, resize_nearest(image, width, height)))
            else:
                commands.append(message.log_time)
    if not frames:
        raise ValueError(f"{path.name} has no frames from camera {camera}")
    times = np.array([t for t, _ in frames])
    at = np.maximum(np.searchsorted(times, np.array(commands), side="right") - 1, 0)
    return np.stack([img for _, img in frames])[at]


@dataclass
class Steps:
    """Rows of one or more episodes, in order; ``images`` is (N, H, W, 3) uint8 RGB."""

    images: np.ndarray
    joints: np.ndarray
    actions: np.ndarray
    episode_index: np.ndarray
    frame_index: np.ndarray
    rewards: np.ndarray

    def __len__(self) -> int:
        return len(self.joints)

    def episodes(self) -> Iterator[tuple[int, slice]]:
        """(episode_index, row slice) of each episode held."""
        if len(self) == 0:
            return
        cuts = np.flatnonzero(np.diff(self.episode_index)) + 1
        starts = np.concatenate([[0], cuts])
        ends = np.concatenate([cuts, [len(self)]])
        for a, b in zip(starts, ends):
            yield int(self.episode_index[a]), slice(int(a), int(b))


@dataclass
class Step:
    image: np.ndarray
    joints: np.ndarray
    action: np.ndarray
    episode_index: int
    frame_index: int


class Release:
    """A release directory downloaded by :func:`portal_client.datasets.download` (or any copy
    holding its ``lerobot/`` export)."""

    def __init__(self, root):
        self.root = Path(root)
        self.lerobot = self.root / "lerobot" if (self.root / "lerobot").is_dir() else self.root
        info_path = self.lerobot / "meta" / "info.json"
        if not info_path.exists():
            raise FileNotFoundError(f"{info_path} is missing: is {self.root} a downloaded release?")
        self.info = json.loads(info_path.read_text())
        self.fps = int(self.info["fps"])
        files = sorted((self.lerobot / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise FileNotFoundError(f"no episode metadata under {self.lerobot / 'meta' / 'episodes'}")
        rows = []
        for f in files:
            rows.extend(pq.read_table(f).to_pylist())
        self.episodes = sorted(rows, key=lambda r: r["episode_index"])
        self.cameras = [k.removeprefix("observation.images.") for k, v in self.info["features"].items()
                        if v.get("dtype") == "video"]

    def select(self, split: str | None = None, task: str | None = None) -> list[dict]:
        return [e for e in self.episodes
                if (split is None or e.get("portal/split") == split) and (task is None or task in e["tasks"])]

    def tasks(self) -> list[str]:
        return sorted({t for e in self.episodes for t in e["tasks"]})

    def load(self, *, split: str | None = None, task: str | None = None, width: int = 64, height: int = 64,
             camera: str | None = None, images: str = "video") -> Steps:
        """Every step of the selected episodes, images resized to ``width × height``.

        ``images="video"`` takes the frames from the LeRobot export's MP4 files;
        ``images="mcap"`` from the camera messages in the MCAP masters (JPEG, as recorded),
        which is what the portal's offline metric reads and closer to the live camera."""
        if images not in ("video", "mcap"):
            raise ValueError(f"images must be 'video' or 'mcap', not {images!r}")
        episodes = self.select(split, task)
        camera = camera or (self.cameras[0] if self.cameras else None)
        if camera not in self.cameras:
            raise ValueError(f"camera {camera!r} is not in this release (it has {self.cameras})")
        wanted = {e["episode_index"] for e in episodes}
        data = self._rows(episodes, wanted)
        frames_of = self._frames if images == "video" else self._mcap_frames
        images = frames_of(episodes, camera, width, height)
        order = np.lexsort((data["frame_index"], data["episode_index"]))
        out = Steps(
            images=np.zeros((len(order), height, width, 3), np.uint8),
            joints=data["state"][order, :7].astype(np.float32),
            actions=data["action"][order].astype(np.float32),
            episode_index=data["episode_index"][order],
            frame_index=data["frame_index"][order],
            rewards=data["reward"][order],
        )
        for index, rows in out.episodes():
            frames = images[index]
            n = rows.stop - rows.start
            if len(frames) < n:
                raise ValueError(f"episode {index}: {n} rows but only {len(frames)} video frames")
            out.images[rows] = frames[out.frame_index[rows]]
        return out

    def _mcap_frames(self, episodes: list[dict], camera: str, width: int, height: int) -> dict[int, np.ndarray]:
        """Each row's newest camera frame at or before its command, from the MCAP master."""
        out: dict[int, np.ndarray] = {}
        for e in episodes:
            path = self.root / "mcap" / f"{e['portal/episode_id']}.mcap"
            if not path.exists():
                raise FileNotFoundError(f"{path} is missing: download the release with its MCAP masters")
            out[e["episode_index"]] = mcap_frames(path, camera, width, height)
        return out

    def iter_steps(self, **kw) -> Iterator[Step]:
        """Per-step observations and actions, episode by episode (see :meth:`load`)."""
        steps = self.load(**kw)
        for i in range(len(steps)):
            yield Step(steps.images[i], steps.joints[i], steps.actions[i], int(steps.episode_index[i]),
                       int(steps.frame_index[i]))

    def _rows(self, episodes: list[dict], wanted: set[int]) -> dict[str, np.ndarray]:
        cols = {"state": [], "action": [], "episode_index": [], "frame_index": [], "reward": []}
        for chunk, file in sorted({(e["data/chunk_index"], e["data/file_index"]) for e in episodes}):
            path = self.lerobot / self.info["data_path"].format(chunk_index=chunk, file_index=file)
            t = pq.read_table(path, columns=["observation.state", "action", "episode_index", "frame_index",
                                              "next.reward"])
            ep = t.column("episode_index").to_numpy()
            keep = np.isin(ep, list(wanted))
            cols["state"].append(np.asarray(t.column("observation.state").to_pylist(), np.float32)[keep])
            cols["action"].append(np.asarray(t.column("action").to_pylist(), np.float32)[keep])
            cols["episode_index"].append(ep[keep])
            cols["frame_index"].append(t.column("frame_index").to_numpy()[keep])
            cols["reward"].append(t.column("next.reward").to_numpy()[keep])
        if not cols["state"]:
            return {"state": np.zeros((0, 8), np.float32), "action": np.zeros((0, 8), np.float32),
                    "episode_index": np.zeros(0, np.int64), "frame_index": np.zeros(0, np.int64),
                    "reward": np.zeros(0, np.float32)}
        return {k: np.concatenate(v) for k, v in cols.items()}

    def _frames(self, episodes: list[dict], camera: str, width: int, height: int) -> dict[int, np.ndarray]:
        """Each episode's video frames, resized, decoded one video file at a time."""
        import av  # PyAV: FFmpeg's decoders, as LeRobot uses them

        key = f"observation.images.{camera}"
        by_file: dict[tuple[int, int], list[dict]] = {}
        for e in episodes:
            by_file.setdefault((e[f"videos/{key}/chunk_index"], e[f"videos/{key}/file_index"]), []).append(e)
        out: dict[int, np.ndarray] = {}
        for (chunk, file), eps in sorted(by_file.items()):
            path = self.lerobot / self.info["video_path"].format(video_key=key, chunk_index=chunk, file_index=file)
            spans = [(round(e[f"videos/{key}/from_timestamp"] * self.fps), e["length"], e["episode_index"]) for e in eps]
            last = max(a + n for a, n, _ in spans)
            first = {a: (n, idx) for a, n, idx in spans}
            current: tuple[int, int, list] | None = None
            with av.open(str(path)) as container:
                stream = container.streams.video[0]
                stream.thread_type = "AUTO"
                for k, frame in enumerate(container.decode(stream)):
                    if k >= last:
                        break
                    if k in first:
                        n, idx = first[k]
                        current = (k + n, idx, [])
                    if current is not None and k < current[0]:
                        current[2].append(resize_nearest(frame.to_ndarray(format="rgb24"), width, height))
                        if k + 1 == current[0]:
                            out[current[1]] = np.stack(current[2])
                            current = None
            if current is not None and current[2]:
                out[current[1]] = np.stack(current[2])  # short: `load` says so
        missing = [e["episode_index"] for e in episodes if e["episode_index"] not in out]
        if missing:
            raise ValueError(f"episodes {missing[:5]} have no frames in their video files")
        return out
