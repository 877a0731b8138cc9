"""Trains a kit learner on a directory of MCAP recordings (no portal, no release) and writes
its package: with the portal's `policy_grid` example, the quick loop for trying a change to a
task on a learner (docs/benchmarks.md, "What blocks BC on scooping").

    KEEP=demos cargo run --release -p portal --example policy_grid -- expert scooping --starter 50
    python clients/python/tools/train_on_mcaps.py demos/ bc-scooping/ scooping
    cargo run --release -p portal --example policy_grid -- bc-scooping/policy.tar scooping

Rows are built as the release's export builds them: one per `/robot/command`, with the
joints measured at that step and the newest camera frame at or before it (JPEG, as the
kit's ``images="mcap"``). The first 86 % of the files (in name order) train, the rest
validate, about the starter release's split.
"""

import argparse
import json
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from portal_client import bc, vinn
from portal_client.loader import Steps, mcap_frames


def read(path: Path, camera: str, width: int, height: int):
    """Images (the kit's own ``mcap_frames``), joints and commands, one row per command."""
    joints, commands = [], []
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(topics=["/robot/joint_states", "/robot/command"]):
            body = json.loads(message.data)
            if channel.topic == "/robot/joint_states":
                joints.append(body["position"])
            else:
                commands.append(body["position"] + [body["gripper"]])
    images = mcap_frames(path, camera, width, height)
    return images, np.array(joints[: len(commands)], np.float32), np.array(commands, np.float32)


class Recordings:
    """What the learners ask of a release (``load``), over MCAP files."""

    def __init__(self, files: list[Path]):
        self.files = files
        self.cache = {}

    def load(self, *, split, task, width, height, camera=None, images="mcap"):
        cut = round(len(self.files) * 0.86)
        chosen = self.files[:cut] if split == "train" else self.files[cut:]
        parts = []
        for index, path in enumerate(chosen):
            key = (path, camera, width, height)
            if key not in self.cache:
                self.cache[key] = read(path, camera or "front", width, height)
            parts.append((index, *self.cache[key]))
        n = sum(len(a) for _, _, _, a in parts)
        return Steps(
            images=np.concatenate([i for _, i, _, _ in parts]),
            joints=np.concatenate([j for _, _, j, _ in parts]),
            actions=np.concatenate([a for _, _, _, a in parts]),
            episode_index=np.concatenate([np.full(len(a), k) for k, _, _, a in parts]),
            frame_index=np.concatenate([np.arange(len(a)) for _, _, _, a in parts]),
            rewards=np.zeros(n, np.float32),
        )


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("recordings", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("task")
    p.add_argument("--learner", choices=["bc", "vinn"], default="bc")
    args = p.parse_args()
    data = Recordings(sorted(args.recordings.glob("*.mcap")))
    if args.learner == "bc":
        model, _ = bc.train(data, bc.Config(task=args.task), log=print)
        print(bc.export_package(model, args.out))
    else:
        model, _ = vinn.fit(data, vinn.Config(task=args.task), log=print)
        print(vinn.export_package(model, args.out))


if __name__ == "__main__":
    main()
