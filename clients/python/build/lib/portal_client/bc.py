"""A behaviour-cloning baseline in plain numpy: image + joints → a chunk of joint deltas.

The model is a small MLP over the downsampled camera image (the policy's observation, as the
worker resizes it) and the normalised joints. It predicts ``chunk`` actions spaced
``30 / rate_hz`` control steps apart, as joint deltas from the joints at query time (the
portal's ``mode = "delta"``) plus the gripper, so one query drives ``chunk × 30 / rate_hz``
steps (TOTO's quasi open-loop execution). Normalisation is folded into the exported ONNX
graph, so the package needs nothing but the portal.
"""

from __future__ import annotations

import io
import json
import tarfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # Serving a model (Policy, load_model) needs numpy only.
    from .loader import Release, Steps

CONTROL_HZ = 30
# The portal's offline metric looks at most this many queries per demonstration.
MAX_QUERIES_PER_EPISODE = 20


@dataclass
class Contract:
    """What a kit policy sees and does, whichever learner made it: the camera image at
    ``width × height`` and the joints, ``chunk`` joint deltas (+ gripper) per query at
    ``rate_hz``; ``images`` is where training takes the frames from."""

    task: str
    width: int = 32
    height: int = 24
    # The model may average pool × pool pixel blocks first (inside the ONNX graph), with a
    # larger width and height: a smoother image input.
    pool: int = 1
    chunk: int = 8
    rate_hz: int = 10
    seed: int = 0
    camera: str = "front"
    # Where training images come from: "video" (the LeRobot export) or "mcap" (the masters'
    # JPEG camera frames, as recorded: what the portal's offline metric reads).
    images: str = "mcap"

    @property
    def stride(self) -> int:
        if CONTROL_HZ % self.rate_hz:
            raise ValueError(f"rate_hz must divide {CONTROL_HZ}")
        return CONTROL_HZ // self.rate_hz


@dataclass
class Config(Contract):
    hidden: int = 256
    epochs: int = 40
    batch: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-5
    # Gaussian noise (rad) added to the input joints in training, with the targets kept where
    # the expert went: the model learns to steer back onto the demonstrations (cf. DART).
    joint_noise: float = 0.0
    # Gaussian pixel noise (in 0..255 units) in training: the release's frames went through
    # video compression, the live camera's did not; noise keeps the model from leaning on
    # compression artifacts.
    image_noise: float = 0.0
    # Random per-sample contrast (×1 ± jitter) and brightness (± jitter / 3) in training,
    # against the colour shift video compression puts between the release and the camera.
    color_jitter: float = 0.0


@dataclass
class Model:
    config: Config
    weights: list[np.ndarray]
    img_mean: np.ndarray
    img_scale: float
    joint_mean: np.ndarray
    joint_std: np.ndarray
    out_mean: np.ndarray
    out_std: np.ndarray
    history: list[dict] = field(default_factory=list)

    def features(self, images: np.ndarray, joints: np.ndarray) -> np.ndarray:
        return _features(images, joints, self.img_mean, self.img_scale, self.joint_mean, self.joint_std,
                         self.config.pool)

    def predict(self, images: np.ndarray, joints: np.ndarray) -> np.ndarray:
        """(N, chunk, 8): joint deltas and gripper per step of the chunk."""
        y = _forward(self.weights, self.features(images, joints))[-1]
        y = y * self.out_std + self.out_mean
        return y.reshape(len(joints), self.config.chunk, 8)


def image_vector(images: np.ndarray, pool: int = 1) -> np.ndarray:
    """(N, H, W, 3) uint8 → (N, 3·H'·W') in [0, 1], in NCHW order (the ONNX input's), after
    averaging ``pool × pool`` blocks (H' = H / pool), as the exported graph's AveragePool."""
    x = images.astype(np.float32) / 255.0
    if pool > 1:
        n, h, w, c = x.shape
        x = x[:, : h // pool * pool, : w // pool * pool].reshape(n, h // pool, pool, w // pool, pool, c).mean(axis=(2, 4))
    return x.transpose(0, 3, 1, 2).reshape(len(images), -1)


def _features(images, joints, img_mean, img_scale, joint_mean, joint_std, pool) -> np.ndarray:
    img = (image_vector(images, pool) - img_mean) / img_scale
    j = (joints - joint_mean) / joint_std
    return np.concatenate([img, j], axis=1).astype(np.float32)


def targets(steps: Steps, chunk: int, stride: int) -> np.ndarray:
    """For every row: the recorded commands ``0, stride, …, (chunk-1)·stride`` steps ahead
    (held at the episode's last command), as deltas from the row's joints, plus the gripper."""
    out = np.zeros((len(steps), chunk, 8), np.float32)
    for _, rows in steps.episodes():
        n = rows.stop - rows.start
        k = np.arange(n)
        for i in range(chunk):
            r = rows.start + np.minimum(k + i * stride, n - 1)
            out[rows, i, :7] = steps.actions[r, :7] - steps.joints[rows]
            out[rows, i, 7] = steps.actions[r, 7]
    return out


def _init(sizes: list[int], rng: np.random.Generator) -> list[np.ndarray]:
    ws = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        ws.append((rng.standard_normal((a, b)) * np.sqrt(2.0 / a)).astype(np.float32))
        ws.append(np.zeros(b, np.float32))
    return ws


def _forward(ws: list[np.ndarray], x: np.ndarray) -> list[np.ndarray]:
    acts = [x]
    for i in range(0, len(ws), 2):
        z = acts[-1] @ ws[i] + ws[i + 1]
        acts.append(np.maximum(z, 0) if i + 2 < len(ws) else z)
    return acts


def _backward(ws: list[np.ndarray], acts: list[np.ndarray], grad: np.ndarray) -> list[np.ndarray]:
    grads = [None] * len(ws)
    for i in range(len(ws) - 2, -1, -2):
        grads[i] = acts[i // 2].T @ grad
        grads[i + 1] = grad.sum(axis=0)
        if i:
            grad = (grad @ ws[i].T) * (acts[i // 2] > 0)
    return grads


def train(release: Release, config: Config, *, max_steps: int | None = None, log=print) -> tuple[Model, Steps]:
    """Trains on the release's train split of ``config.task``; returns the model and the
    validation split's steps (for :func:`offline_mse`)."""
    started = time.monotonic()
    train_steps = release.load(split="train", task=config.task, width=config.width, height=config.height,
                               camera=config.camera, images=config.images)
    val_steps = release.load(split="validation", task=config.task, width=config.width, height=config.height,
                             camera=config.camera, images=config.images)
    if len(train_steps) == 0:
        raise ValueError(f"the release has no train episodes of {config.task}")
    log(f"loaded {len(train_steps)} train and {len(val_steps)} validation steps "
        f"in {time.monotonic() - started:.1f} s")
    rng = np.random.default_rng(config.seed)
    if config.width % config.pool or config.height % config.pool:
        raise ValueError(f"width and height must be multiples of pool ({config.pool})")
    img = image_vector(train_steps.images, config.pool)
    img_mean = img.mean(axis=0)
    img_scale = float(img.std()) or 1.0
    joint_mean = train_steps.joints.mean(axis=0)
    joint_std = np.maximum(train_steps.joints.std(axis=0), 1e-3)
    x = _features(train_steps.images, train_steps.joints, img_mean, img_scale, joint_mean, joint_std, config.pool)
    y = targets(train_steps, config.chunk, config.stride).reshape(len(train_steps), -1)
    out_mean = y.mean(axis=0)
    out_std = np.maximum(y.std(axis=0), 1e-3)
    joint_dims = np.tile(np.r_[np.ones(7, bool), False], config.chunk)
    ws = _init([x.shape[1], config.hidden, config.hidden, y.shape[1]], rng)
    m = [np.zeros_like(w) for w in ws]
    v = [np.zeros_like(w) for w in ws]
    b1, b2, eps = 0.9, 0.999, 1e-8
    step = 0
    model = Model(config, ws, img_mean, img_scale, joint_mean, joint_std, out_mean, out_std)
    for epoch in range(config.epochs):
        order = rng.permutation(len(x))
        losses = []
        for at in range(0, len(order), config.batch):
            idx = order[at:at + config.batch]
            xb, yb = x[idx], y[idx]
            # Fancy indexing copied the batch: it may be changed in place.
            img_dims = xb.shape[1] - 7
            if config.color_jitter > 0:
                j = config.color_jitter
                gain = rng.uniform(1 - j, 1 + j, (len(idx), 1)).astype(np.float32)
                shift = rng.uniform(-j / 3, j / 3, (len(idx), 1)).astype(np.float32)
                raw = xb[:, :img_dims] * img_scale + img_mean
                xb[:, :img_dims] = (gain * raw + shift - img_mean) / img_scale
            if config.image_noise > 0:
                xb[:, :img_dims] += rng.standard_normal((len(idx), img_dims), dtype=np.float32) * (
                    config.image_noise / 255.0 / img_scale)
            if config.joint_noise > 0:
                noise = (rng.standard_normal((len(idx), 7)) * config.joint_noise).astype(np.float32)
                xb[:, -7:] += noise / joint_std
                yb[:, joint_dims] -= np.tile(noise, config.chunk)
            acts = _forward(ws, xb)
            err = acts[-1] - (yb - out_mean) / out_std
            losses.append(float((err ** 2).mean()))
            grads = _backward(ws, acts, 2 * err / err.size)
            step += 1
            lr = config.lr * 0.5 * (1 + np.cos(np.pi * min(epoch / max(config.epochs, 1), 1.0)))
            for i, g in enumerate(grads):
                g = g + config.weight_decay * ws[i]
                m[i] = b1 * m[i] + (1 - b1) * g
                v[i] = b2 * v[i] + (1 - b2) * g * g
                ws[i] -= lr * (m[i] / (1 - b1 ** step)) / (np.sqrt(v[i] / (1 - b2 ** step)) + eps)
            if max_steps is not None and step >= max_steps:
                break
        entry = {"epoch": epoch + 1, "loss": float(np.mean(losses))}
        if len(val_steps) and (epoch + 1 == config.epochs or (epoch + 1) % 10 == 0 or max_steps):
            entry["offline_mse"] = offline_mse(model, val_steps)
        model.history.append(entry)
        log(" ".join(f"{k}={v:.5g}" if isinstance(v, float) else f"{k}={v}" for k, v in entry.items()))
        if max_steps is not None and step >= max_steps:
            break
    log(f"trained in {time.monotonic() - started:.1f} s")
    return model, val_steps


def offline_mse(model: Model, steps: Steps) -> float | None:
    """The portal's offline metric (``docs/leaderboard.md``): at query points every ``chunk``
    actions along each demonstration (at most 20 per episode), the chunk's absolute joint
    targets against the recorded commands at the same times; mean squared error over the 7
    joints, rad²."""
    c = model.config
    sse, count = 0.0, 0
    for _, rows in steps.episodes():
        n = rows.stop - rows.start
        queries = np.arange(0, n, c.chunk * c.stride)[:MAX_QUERIES_PER_EPISODE]
        at = rows.start + queries
        pred = model.predict(steps.images[at], steps.joints[at])
        for q, k in enumerate(queries):
            for i in range(c.chunk):
                r = k + i * c.stride
                if r >= n:
                    break
                target = pred[q, i, :7] + steps.joints[rows.start + k]
                sse += float(((target - steps.actions[rows.start + r, :7]) ** 2).sum())
                count += 7
    return sse / count if count else None


def graph_constants(model: Model) -> dict[str, np.ndarray]:
    """The exported graph's constants, float32 as stored: :func:`export_onnx` and
    :class:`Policy` compute from exactly these."""
    w = model.weights
    f32 = np.float32
    return {
        "img_mean": np.asarray(model.img_mean, f32).reshape(1, -1),
        "img_inv": np.array([1.0 / model.img_scale], f32),
        "joint_mean": np.asarray(model.joint_mean, f32).reshape(1, 7),
        "joint_inv": (1.0 / np.asarray(model.joint_std, np.float64)).astype(f32).reshape(1, 7),
        "W1": w[0], "b1": w[1], "W2": w[2], "b2": w[3], "W3": w[4], "b3": w[5],
        "out_std": np.asarray(model.out_std, f32).reshape(1, -1),
        "out_mean": np.asarray(model.out_mean, f32).reshape(1, -1),
    }


def export_onnx(model: Model, path: str | Path) -> Path:
    """Writes the model as ONNX: inputs ``image`` [1, 3, H, W] and ``joints`` [1, 7], output
    ``actions`` [1, chunk, 8]; normalisation is part of the graph. The graph computes in
    float64 from float32 inputs and weights, and rounds its output to float32 once: any
    runtime (and :class:`Policy`, serving the same model over the network) then gives the same
    float32 actions to the bit, whatever order its matrix products sum in. Physics amplifies
    a last-bit difference into another trial."""
    from onnx import helper

    def body(image: str) -> list:
        return [
            helper.make_node("Sub", [image, "img_mean_d"], ["img_c"]),
            helper.make_node("Mul", ["img_c", "img_inv_d"], ["img_n"]),
            helper.make_node("Sub", ["joints_d", "joint_mean_d"], ["j_c"]),
            helper.make_node("Mul", ["j_c", "joint_inv_d"], ["j_n"]),
            helper.make_node("Concat", ["img_n", "j_n"], ["x"], axis=1),
            helper.make_node("Gemm", ["x", "W1_d", "b1_d"], ["z1"]),
            helper.make_node("Relu", ["z1"], ["h1"]),
            helper.make_node("Gemm", ["h1", "W2_d", "b2_d"], ["z2"]),
            helper.make_node("Relu", ["z2"], ["h2"]),
            helper.make_node("Gemm", ["h2", "W3_d", "b3_d"], ["y"]),
            helper.make_node("Mul", ["y", "out_std_d"], ["y_s"]),
            helper.make_node("Add", ["y_s", "out_mean_d"], ["y_d"]),
        ]

    return float64_graph("portal_client_bc", model.config, graph_constants(model), {}, body, "y_d", path)


def float64_graph(name: str, config, consts: dict[str, np.ndarray], ints: dict[str, list[int]], body,
                  output: str, path: str | Path) -> Path:
    """The kit's ONNX graphs: ``image`` [1, 3, H, W] and ``joints`` [1, 7] (float32) in, cast to
    float64 with every constant (``<name>_d``), the image pooled and flattened, ``body(image)``'s
    nodes, and ``output`` (float64, ``chunk × 8`` per row) rounded to float32 ``actions``
    [1, chunk, 8] once, at the end."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    c = config
    inits = [numpy_helper.from_array(np.asarray(v, np.float32), name=k) for k, v in consts.items()]
    ints = {"flat": [1, -1], "chunked": [1, c.chunk, 8], **ints}
    inits += [numpy_helper.from_array(np.array(v, np.int64), name=k) for k, v in ints.items()]
    nodes = [helper.make_node("Cast", [k], [f"{k}_d"], to=TensorProto.DOUBLE) for k in ["image", "joints", *consts]]
    pooled = "image_d"
    if c.pool > 1:
        nodes.append(helper.make_node("AveragePool", ["image_d"], ["pooled"], kernel_shape=[c.pool, c.pool],
                                      strides=[c.pool, c.pool]))
        pooled = "pooled"
    nodes.append(helper.make_node("Reshape", [pooled, "flat"], ["img_flat"]))
    nodes += body("img_flat")
    nodes += [helper.make_node("Reshape", [output, "chunked"], ["actions_d"]),
              helper.make_node("Cast", ["actions_d"], ["actions"], to=TensorProto.FLOAT)]
    graph = helper.make_graph(
        nodes, name,
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, c.height, c.width]),
         helper.make_tensor_value_info("joints", TensorProto.FLOAT, [1, 7])],
        [helper.make_tensor_value_info("actions", TensorProto.FLOAT, [1, c.chunk, 8])],
        inits,
    )
    onnx_model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="portal-client")
    onnx_model.ir_version = 8
    onnx.checker.check_model(onnx_model)
    path = Path(path)
    onnx.save(onnx_model, str(path))
    return path


def observation_inputs(config, obs: dict) -> tuple[np.ndarray, np.ndarray]:
    """The remote contract's observation as the exported graphs see it, in float64: the image
    vector (bytes / 255 in float32, as the portal computes the ONNX input, NCHW, pooled,
    flattened: [1, D]) and the joints [1, 7]."""
    c = config
    image = np.asarray(obs[IMAGE_KEY])
    if image.shape != (c.height, c.width, 3) or image.dtype != np.uint8:
        raise ValueError(f"{IMAGE_KEY} must be uint8 [{c.height}, {c.width}, 3], not {image.dtype} {list(image.shape)}")
    joints = np.asarray(obs[JOINTS_KEY], np.float32).reshape(1, 7).astype(np.float64)
    x = (image.astype(np.float32).transpose(2, 0, 1)[None] / np.float32(255.0)).astype(np.float64)
    if c.pool > 1:
        p = c.pool
        x = x.reshape(1, 3, c.height // p, p, c.width // p, p).mean(axis=(3, 5))
    return x.reshape(1, -1), joints


def manifest_toml(config: Config, model_file: str = "model.onnx") -> str:
    """The ``policy.toml`` that matches :func:`export_onnx` (``docs/policy-format.md``)."""
    return "\n".join([
        "format = 1",
        f'task = "{config.task}"',
        "",
        "[model]",
        f'file = "{model_file}"',
        "",
        "[observation.image]",
        'input = "image"',
        f'camera = "{config.camera}"',
        f"width = {config.width}",
        f"height = {config.height}",
        'layout = "nchw"',
        "",
        "[observation.joints]",
        'input = "joints"',
        "",
        "[action]",
        'output = "actions"',
        f"chunk = {config.chunk}",
        f"rate_hz = {config.rate_hz}",
        'mode = "delta"',
        "",
    ])


def write_package(model_path: str | Path, manifest: str, out: str | Path) -> Path:
    """A policy package: a plain tar with ``policy.toml`` and the model at its top level."""
    model_path = Path(model_path)
    return _tar(out, [("policy.toml", manifest.encode()), (model_path.name, model_path.read_bytes())])


def _tar(out: str | Path, files: list[tuple[str, bytes]]) -> Path:
    out = Path(out)
    with tarfile.open(out, "w") as tar:
        for name, data in files:
            info = tarfile.TarInfo(name)
            info.size = len(data)
            info.mode = 0o644
            info.mtime = int(time.time())
            tar.addfile(info, io.BytesIO(data))
    return out


def save_report(model, path: str | Path, **extra) -> Path:
    """Training settings and history (a BC or nearest-neighbour model) as JSON, next to the package."""
    path = Path(path)
    path.write_text(json.dumps({"config": asdict(model.config), "history": getattr(model, "history", []), **extra}, indent=1))
    return path


def export_package(model: Model, out_dir: str | Path) -> Path:
    """``model.onnx``, ``policy.toml`` and ``policy.tar`` in ``out_dir``, and the weights as
    ``model.npz`` (to serve the same model, :class:`Policy`); returns the tar."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    onnx_path = export_onnx(model, out_dir / "model.onnx")
    save_model(model, out_dir / "model.npz")
    manifest = manifest_toml(model.config)
    (out_dir / "policy.toml").write_text(manifest)
    return write_package(onnx_path, manifest, out_dir / "policy.tar")


# The remote contract's keys (openpi's DROID names, docs/remote-policies.md).
IMAGE_KEY = "observation/image"
JOINTS_KEY = "observation/joint_position"


def remote_manifest_toml(config: Config, url: str | None = None, max_sessions: int = 1) -> str:
    """``policy.toml`` format 2 for the model served as a :class:`Policy`: at ``url`` (an
    openpi-compatible server), or through ``portal-client serve-policy`` (``url=None``). It is
    the ONNX package's contract: the same image, stretched as the ONNX input is, every action of
    each chunk executed."""
    where = f'url = "{url}"' if url else "agent = true"
    return "\n".join([
        "format = 2",
        f'task = "{config.task}"',
        "",
        "[remote]",
        where,
        f"max_sessions = {max_sessions}",
        "",
        f"[observation.images.{config.camera}]",
        f'key = "{IMAGE_KEY}"',
        f"width = {config.width}",
        f"height = {config.height}",
        'resize = "stretch"',
        "",
        "[observation.joints]",
        f'key = "{JOINTS_KEY}"',
        "",
        "[action]",
        'key = "actions"',
        f"chunk = {config.chunk}",
        f"horizon = {config.chunk}",
        f"rate_hz = {config.rate_hz}",
        'mode = "delta"',
        "",
    ])


def write_remote_package(manifest: str, out: str | Path) -> Path:
    """A remote policy's package: a plain tar holding only ``policy.toml``."""
    return _tar(out, [("policy.toml", manifest.encode())])


def save_model(model: Model, path: str | Path) -> Path:
    """The weights, normalisation and settings as one ``.npz`` (no pickles): :func:`load_model`."""
    path = Path(path)
    arrays = {f"w{i}": w for i, w in enumerate(model.weights)}
    arrays.update(learner=np.array("bc"), img_mean=model.img_mean, img_scale=np.float64(model.img_scale), joint_mean=model.joint_mean,
                  joint_std=model.joint_std, out_mean=model.out_mean, out_std=model.out_std,
                  config=np.array(json.dumps(asdict(model.config))))
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    return path


def load_model(path: str | Path) -> Model:
    """A model saved by :func:`save_model` (``model.npz`` from ``portal-client train``)."""
    with np.load(Path(path), allow_pickle=False) as z:
        if "learner" not in z.files or str(z["learner"]) != "bc":
            raise ValueError(f"{path} is not a behaviour-cloning model (portal_client.bc.save_model)")
        config = Config(**json.loads(str(z["config"])))
        weights = [z[f"w{i}"] for i in range(sum(1 for k in z.files if k[0] == "w" and k[1:].isdigit()))]
        return Model(config, weights, z["img_mean"], float(z["img_scale"]), z["joint_mean"], z["joint_std"],
                     z["out_mean"], z["out_std"])


class Policy:
    """The model as an openpi policy: ``infer(obs)`` answers :func:`remote_manifest_toml`'s
    contract. Serve it with ``portal-client serve-policy ID --model model.npz`` or from any
    openpi-compatible server. It computes what the exported ONNX graph computes, operation by
    operation, in float64 from the same float32 constants, rounding to float32 at the end: the
    same actions to the bit as the ONNX package on the same observation."""

    def __init__(self, model: Model | str | Path):
        self.model = model if isinstance(model, Model) else load_model(model)
        c = self.model.config
        self._k = {k: v.astype(np.float64) for k, v in graph_constants(self.model).items()}
        self.metadata = {"policy": "portal-client bc", "task": c.task, "image": [c.height, c.width, 3],
                         "chunk": c.chunk, "rate_hz": c.rate_hz}

    def infer(self, obs: dict) -> dict:
        c, k = self.model.config, self._k
        x, joints = observation_inputs(c, obs)
        h = np.concatenate([(x - k["img_mean"]) * k["img_inv"],
                            (joints - k["joint_mean"]) * k["joint_inv"]], axis=1)
        for i in (1, 2, 3):
            h = h @ k[f"W{i}"] + k[f"b{i}"]
            if i < 3:
                h = np.maximum(h, 0.0)
        y = h * k["out_std"] + k["out_mean"]
        return {"actions": y.reshape(c.chunk, 8).astype(np.float32)}
