"""The kit's learners (``bc``: behaviour cloning, ``vinn``: nearest neighbours) and the served
policy of a model either of them saved (``model.npz``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import bc, vinn

LEARNERS = {"bc": bc, "vinn": vinn}


def learner_of(path: str | Path) -> str:
    """Which learner saved ``model.npz``."""
    with np.load(Path(path), allow_pickle=False) as z:
        if "learner" not in z.files:
            raise ValueError(f"{path} is not a model portal-client train saved")
        return str(z["learner"])


def policy(path: str | Path):
    """The openpi policy object (``infer(obs)``) of a saved model, whichever learner made it."""
    name = learner_of(path)
    if name not in LEARNERS:
        raise ValueError(f"{path} was saved by an unknown learner {name!r}")
    return LEARNERS[name].Policy(path)
