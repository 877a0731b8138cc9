"""A nearest-neighbour baseline (TOTO's VINN in the small): embed the observation, act as the
``k`` nearest demonstration steps did, weighted by their distance.

VINN embeds images with a self-supervised ResNet; here the embedding is fixed and cheap: the
(pooled) camera image projected onto its first principal components over the training steps,
each scaled to unit variance, beside the normalised joints (``joint_weight`` sets how much
they count). Every training step is a row of the table with the chunk of joint deltas the
demonstration commanded from there (BC's targets, ``bc.targets``). At query time the ``k``
nearest rows by Euclidean distance vote with weights ``softmax(-d / temperature)``
(``temperature`` defaults to the mean nearest-neighbour distance in training).

The table is part of the exported ONNX graph (a distance, a TopK, a Gather and a weighted
sum), which, like BC's, computes in float64 and rounds its actions to float32 once, so the
graph and :class:`Policy` (the same model served, ``portal-client serve-policy --model``) give
the same actions to the bit. Rows with the same embedding (the expert holds still at the start
and end of each demonstration) are merged, their actions averaged, so the ``k`` nearest are
never a tie that two runtimes could break apart.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from . import bc

if TYPE_CHECKING:
    from .loader import Release

# Rows the principal components are fitted on (a sample of the training steps).
PCA_SAMPLE = 4096


@dataclass
class Config(bc.Contract):
    # Neighbours that vote, and the embedding's image components.
    k: int = 8
    components: int = 32
    joint_weight: float = 1.0
    # None: the mean distance to the nearest other row in training.
    temperature: float | None = None


@dataclass
class Model:
    config: Config
    img_mean: np.ndarray  # (D,) float32, the image vector's mean
    basis: np.ndarray  # (D, components) float32, principal axes divided by their std
    joint_mean: np.ndarray  # (7,)
    joint_scale: np.ndarray  # (7,) joint_weight / std
    table: np.ndarray  # (N, components + 7) float32, the embedded rows
    actions: np.ndarray  # (N, chunk * 8) float32, what each row's demonstration commanded
    temperature: float

    def predict(self, images: np.ndarray, joints: np.ndarray) -> np.ndarray:
        """(N, chunk, 8): joint deltas and gripper, as :class:`Policy` computes them."""
        policy = Policy(self)
        return np.stack([policy.infer({bc.IMAGE_KEY: im, bc.JOINTS_KEY: j})["actions"] for im, j in zip(images, joints)])


def _embed(model_or_parts, x_img: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """float64 embedding of image vectors (N, D) and joints (N, 7), as the graph computes it."""
    img_mean, basis, joint_mean, joint_scale = model_or_parts
    f = np.float64
    img = (x_img.astype(f) - img_mean.astype(f)) @ basis.astype(f)
    j = (joints.astype(np.float32).astype(f) - joint_mean.astype(f)) * joint_scale.astype(f)
    return np.concatenate([img, j], axis=1)


def fit(release: Release, config: Config, *, log=print) -> tuple[Model, object]:
    """Builds the table from the release's train split of ``config.task``; returns the model and
    the validation split's steps (for :func:`bc.offline_mse`)."""
    started = time.monotonic()
    load = dict(task=config.task, width=config.width, height=config.height, camera=config.camera, images=config.images)
    train_steps = release.load(split="train", **load)
    val_steps = release.load(split="validation", **load)
    if len(train_steps) == 0:
        raise ValueError(f"the release has no train episodes of {config.task}")
    if config.width % config.pool or config.height % config.pool:
        raise ValueError(f"width and height must be multiples of pool ({config.pool})")
    rng = np.random.default_rng(config.seed)
    x = bc.image_vector(train_steps.images, config.pool)
    img_mean = x.mean(axis=0).astype(np.float32)
    sample = x[rng.choice(len(x), min(len(x), PCA_SAMPLE), replace=False)] - img_mean
    _, sv, vt = np.linalg.svd(sample.astype(np.float64), full_matrices=False)
    n = min(config.components, vt.shape[0])
    std = np.maximum(sv[:n] / np.sqrt(max(len(sample) - 1, 1)), 1e-6)
    basis = (vt[:n].T / std).astype(np.float32)
    joint_mean = train_steps.joints.mean(axis=0).astype(np.float32)
    joint_scale = (config.joint_weight / np.maximum(train_steps.joints.std(axis=0), 1e-3)).astype(np.float32)
    parts = (img_mean, basis, joint_mean, joint_scale)
    table = _embed(parts, x, train_steps.joints).astype(np.float32)
    actions = bc.targets(train_steps, config.chunk, config.stride).reshape(len(train_steps), -1)
    # Merge rows whose (float32) embeddings are equal: no ties among the nearest.
    table, inverse = np.unique(table, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    merged = np.zeros((len(table), actions.shape[1]), np.float64)
    np.add.at(merged, inverse, actions)
    merged /= np.bincount(inverse, minlength=len(table))[:, None]
    temperature = config.temperature
    if temperature is None:
        probe = table[rng.choice(len(table), min(len(table), 512), replace=False)].astype(np.float64)
        d = np.sqrt(((probe[:, None, :] - table[None, :, :].astype(np.float64)) ** 2).sum(axis=2))
        d[d == 0] = np.inf
        temperature = float(np.mean(d.min(axis=1))) if len(table) > 1 else 1.0
    model = Model(config, img_mean, basis, joint_mean, joint_scale, table, merged.astype(np.float32), max(temperature, 1e-6))
    log(f"{len(train_steps)} train steps, {len(table)} distinct rows, {n} image components, "
        f"temperature {model.temperature:.3g}, in {time.monotonic() - started:.1f} s")
    return model, val_steps


def graph_constants(model: Model) -> dict[str, np.ndarray]:
    """The exported graph's constants, float32 as stored: :func:`export_onnx` and
    :class:`Policy` compute from exactly these."""
    return {
        "img_mean": model.img_mean.reshape(1, -1).astype(np.float32),
        "basis": model.basis.astype(np.float32),
        "joint_mean": model.joint_mean.reshape(1, 7).astype(np.float32),
        "joint_scale": model.joint_scale.reshape(1, 7).astype(np.float32),
        "table": model.table.astype(np.float32),
        "actions_table": model.actions.astype(np.float32),
        "neg_inv_temperature": np.array([-1.0 / model.temperature], np.float32),
    }


def export_onnx(model: Model, path: str | Path) -> Path:
    """The model as ONNX with BC's inputs and output (``image`` [1, 3, H, W], ``joints`` [1, 7]
    → ``actions`` [1, chunk, 8]), in float64 inside (:func:`bc.float64_graph`)."""
    from onnx import helper

    def body(image: str) -> list:
        return [
            helper.make_node("Sub", [image, "img_mean_d"], ["img_c"]),
            helper.make_node("MatMul", ["img_c", "basis_d"], ["img_z"]),
            helper.make_node("Sub", ["joints_d", "joint_mean_d"], ["j_c"]),
            helper.make_node("Mul", ["j_c", "joint_scale_d"], ["j_z"]),
            helper.make_node("Concat", ["img_z", "j_z"], ["z"], axis=1),
            # Squared distances to every row: (table - z)², summed per row.
            helper.make_node("Sub", ["table_d", "z"], ["diff"]),
            helper.make_node("Mul", ["diff", "diff"], ["sq"]),
            helper.make_node("ReduceSum", ["sq", "axis1"], ["d2"], keepdims=0),
            helper.make_node("Unsqueeze", ["d2", "axis0"], ["d2_row"]),
            helper.make_node("TopK", ["d2_row", "k"], ["near_d2", "near"], axis=1, largest=0, sorted=1),
            helper.make_node("Sqrt", ["near_d2"], ["near_d"]),
            helper.make_node("Mul", ["near_d", "neg_inv_temperature_d"], ["logits"]),
            helper.make_node("Softmax", ["logits"], ["weights"], axis=1),
            helper.make_node("Squeeze", ["near", "axis0"], ["near_flat"]),
            helper.make_node("Gather", ["actions_table_d", "near_flat"], ["votes"], axis=0),
            helper.make_node("MatMul", ["weights", "votes"], ["mixed"]),
        ]

    ints = {"k": [min(model.config.k, len(model.table))], "axis0": [0], "axis1": [1]}
    return bc.float64_graph("portal_client_vinn", model.config, graph_constants(model), ints, body, "mixed", path)


def save_model(model: Model, path: str | Path) -> Path:
    """The table, embedding and settings as one ``.npz`` (no pickles): :func:`load_model`."""
    path = Path(path)
    with open(path, "wb") as f:
        np.savez(f, learner=np.array("vinn"), config=np.array(json.dumps(asdict(model.config))),
                 img_mean=model.img_mean, basis=model.basis, joint_mean=model.joint_mean,
                 joint_scale=model.joint_scale, table=model.table, actions=model.actions,
                 temperature=np.float64(model.temperature))
    return path


def load_model(path: str | Path) -> Model:
    with np.load(Path(path), allow_pickle=False) as z:
        if "learner" not in z.files or str(z["learner"]) != "vinn":
            raise ValueError(f"{path} is not a nearest-neighbour model (portal_client.vinn.save_model)")
        return Model(Config(**json.loads(str(z["config"]))), z["img_mean"], z["basis"], z["joint_mean"], z["joint_scale"],
                     z["table"], z["actions"], float(z["temperature"]))


def export_package(model: Model, out_dir: str | Path) -> Path:
    """As :func:`bc.export_package`: ``model.onnx``, ``policy.toml``, ``policy.tar`` and
    ``model.npz`` in ``out_dir``; returns the tar."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    onnx_path = export_onnx(model, out_dir / "model.onnx")
    save_model(model, out_dir / "model.npz")
    manifest = bc.manifest_toml(model.config)
    (out_dir / "policy.toml").write_text(manifest)
    return bc.write_package(onnx_path, manifest, out_dir / "policy.tar")


class Policy:
    """The model as an openpi policy (``infer(obs)``, :func:`bc.remote_manifest_toml`'s
    contract): what the exported graph computes, operation by operation, in float64."""

    def __init__(self, model: Model | str | Path):
        self.model = model if isinstance(model, Model) else load_model(model)
        c = self.model.config
        self._k = {n: v.astype(np.float64) for n, v in graph_constants(self.model).items()}
        self._n = min(c.k, len(self.model.table))
        self.metadata = {"policy": "portal-client vinn", "task": c.task, "image": [c.height, c.width, 3],
                         "chunk": c.chunk, "rate_hz": c.rate_hz, "k": self._n, "rows": len(self.model.table)}

    def infer(self, obs: dict) -> dict:
        c, k = self.model.config, self._k
        x, joints = bc.observation_inputs(c, obs)
        z = np.concatenate([(x - k["img_mean"]) @ k["basis"], (joints - k["joint_mean"]) * k["joint_scale"]], axis=1)
        diff = k["table"] - z
        d2 = (diff * diff).sum(axis=1)
        near = np.argsort(d2, kind="stable")[: self._n]
        logits = np.sqrt(d2[near]) * k["neg_inv_temperature"][0]
        w = np.exp(logits - logits.max())
        w /= w.sum()
        mixed = w @ k["actions_table"][near]
        return {"actions": mixed.reshape(c.chunk, 8).astype(np.float32)}
