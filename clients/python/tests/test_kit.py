"""The starter kit's loop against a real portal: download the starter release, load it, train
a few steps, export, validate (a broken export gets the server's own error), submit, watch to
the end; and the client's behaviour on errors."""

from __future__ import annotations

import dataclasses
import hashlib
import http.server
import io
import json
import math
import os
import re
import subprocess
import sys
import tarfile
import threading
import time

import requests
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx.reference import ReferenceEvaluator

from portal_client import bc, cli, datasets, learners, vinn
from portal_client.api import ApiError, Client, NotSignedIn
from portal_client.loader import Release, resize_nearest

TASK = "pouring"


@pytest.fixture(scope="module")
def client(portal) -> Client:
    return Client(portal.url, portal.token, progress=False)


@pytest.fixture(scope="module")
def release_dir(client, starter_release, tmp_path_factory) -> Path:
    return datasets.download(client, "toto-sim", "2.0.0", tmp_path_factory.mktemp("release") / "toto-sim")


def test_download_verifies_every_file_and_resumes(client, starter_release, release_dir):
    files = starter_release["files"]
    assert files, "the manifest lists the release's files"
    for f in files:
        path = release_dir / f["path"]
        assert path.stat().st_size == f["bytes"], f["path"]
        assert hashlib.sha256(path.read_bytes()).hexdigest() == f["sha256"], f["path"]
    assert json.loads((release_dir / "manifest.json").read_text())["version"] == "2.0.0"

    # An interrupted download continues from where it stopped; a corrupted file is replaced.
    video = next(f for f in files if f["path"].endswith(".mp4"))
    target = release_dir / video["path"]
    whole = target.read_bytes()
    target.unlink()
    target.with_name(target.name + ".part").write_bytes(whole[: len(whole) // 2])
    parquet = next(f for f in files if f["path"].endswith("data/chunk-000/file-000.parquet"))
    (release_dir / parquet["path"]).write_bytes(b"not the file")
    datasets.download(client, "toto-sim", "2.0.0", release_dir)
    assert target.read_bytes() == whole
    assert not target.with_name(target.name + ".part").exists()
    assert hashlib.sha256((release_dir / parquet["path"]).read_bytes()).hexdigest() == parquet["sha256"]

    with pytest.raises(ApiError) as e:
        datasets.download(client, "toto-sim", "9.9.9", release_dir / "none")
    assert e.value.status == 404


def test_train_help_says_every_default(capsys):
    with pytest.raises(SystemExit):
        cli.parser().parse_args(["train", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for option, default in [("--epochs", bc.Config.epochs), ("--chunk", bc.Config.chunk), ("--learner", "bc"),
                            ("--k", vinn.Config.k), ("--seed", 0)]:
        assert f"(default: {default})" in text.split(option, 2)[-1].split("--", 1)[0], option
    assert "(default: None)" not in text


def test_the_kit_prints_the_portals_reward_interval():
    stats = {"trials": 36, "reward_mean": 5.1, "reward_std": 11.0, "reward_ci_low": 1.39, "reward_ci_high": 8.81,
             "successes": 1, "success_ci_low": 0.005, "success_ci_high": 0.14}
    assert "(95 % CI 1.4–8.8)" in cli.describe(stats), "the portal's Student's t interval, not one of the kit's own"
    assert "CI" not in cli.describe({**stats, "reward_ci_low": None, "reward_ci_high": None})


def test_unsafe_manifest_paths_are_refused():
    for bad in ["../evil", "/etc/passwd", "a/../../b", "a\\b", ""]:
        with pytest.raises(ValueError):
            datasets._safe_relative(bad)


def test_the_loader_yields_steps_as_a_policy_sees_them(starter_release, release_dir):
    rel = Release(release_dir)
    assert rel.fps == 30 and rel.cameras == ["front"]
    episodes = {e["id"]: e for e in starter_release["split_episodes"]}
    for split in ["train", "validation"]:
        want = [e for e in episodes.values() if e["task"] == TASK and e["split"] == split]
        steps = rel.load(split=split, task=TASK, width=32, height=24)
        assert len(steps) == sum(e["steps"] for e in want), split
        assert steps.images.shape == (len(steps), 24, 32, 3) and steps.images.dtype == np.uint8
        assert steps.joints.shape == (len(steps), 7) and steps.actions.shape == (len(steps), 8)
        assert np.isfinite(steps.joints).all() and np.isfinite(steps.actions).all()
        # Frames move during an episode and are images, not blanks.
        for _, rows in steps.episodes():
            frames = steps.images[rows].astype(np.int32)
            assert frames.std() > 5 and np.abs(frames[0] - frames[-1]).mean() > 0.5
    # The masters' camera frames line up with the same rows.
    mcap = rel.load(split="validation", task=TASK, width=32, height=24, images="mcap")
    video = rel.load(split="validation", task=TASK, width=32, height=24)
    assert mcap.images.shape == video.images.shape and (mcap.joints == video.joints).all()
    assert np.abs(mcap.images.astype(int) - video.images.astype(int)).mean() < 4
    with pytest.raises(ValueError, match="images must be"):
        rel.load(split="train", task=TASK, images="png")
    # The frames are the video's own, resized as the worker resizes the camera image.
    one = next(rel.iter_steps(split="train", task=TASK, width=128, height=96))
    assert one.image.shape == (96, 128, 3) and one.frame_index == 0
    grid = np.arange(12 * 16 * 3, dtype=np.uint8).reshape(12, 16, 3)
    assert (resize_nearest(grid, 8, 6) == grid[::2, ::2]).all()


def test_the_export_videos_show_what_the_camera_recorded(release_dir):
    """The LeRobot videos are training data: each frame must be close to the camera image in
    the MCAP master (JPEG, quality 90), not merely similar."""
    import base64

    import av
    from mcap.reader import make_reader

    rel = Release(release_dir)
    ep = rel.select("train", TASK)[0]
    steps = rel.load(split="train", task=TASK, width=128, height=96)
    _, rows = next(steps.episodes())
    codec = av.CodecContext.create("mjpeg", "r")
    diffs, signed = [], []
    with open(release_dir / "mcap" / f"{ep['portal/episode_id']}.mcap", "rb") as f:
        for _, _, message in make_reader(f).iter_messages(topics=["/camera/front/rgb"]):
            jpeg = base64.b64decode(json.loads(message.data)["data"])
            camera = codec.decode(av.Packet(jpeg))[0].to_ndarray(format="rgb24").astype(int)
            row = round(message.log_time / 1e9 * rel.fps)
            if row < rows.stop - rows.start:
                d = steps.images[rows.start + row].astype(int) - camera
                diffs.append(np.abs(d).mean())
                signed.append(d.reshape(-1, 3).mean(axis=0))
    assert len(diffs) > 5
    # Measured: 2.7 levels (the 20–30 quantiser of trial videos and a truncating colour
    # conversion gave 3.0, a range mismatch would give well over 5, a frame off by a step more).
    assert np.mean(diffs) < 3.0, f"video frames differ from the camera's by {np.mean(diffs):.2f} levels on average"
    bias = np.mean(signed, axis=0)
    assert np.abs(bias).max() < 2.5, f"the video's colours are shifted by {bias} levels (R, G, B)"


@pytest.fixture(scope="module")
def trained(release_dir, tmp_path_factory):
    rel = Release(release_dir)
    model, val = bc.train(rel, bc.Config(task=TASK, epochs=1, images="mcap"), max_steps=40, log=lambda *_: None)
    out = tmp_path_factory.mktemp("bc")
    return model, val, bc.export_package(model, out)


def test_the_exported_onnx_computes_what_the_model_does(trained):
    model, val, tar = trained
    onnx_path = tar.parent / "model.onnx"
    onnx.checker.check_model(onnx.load(str(onnx_path)))
    ref = ReferenceEvaluator(str(onnx_path))
    for i in [0, len(val) // 2, len(val) - 1]:
        image = bc.image_vector(val.images[i:i + 1]).reshape(1, 3, 24, 32)
        (got,) = ref.run(None, {"image": image, "joints": val.joints[i:i + 1]})
        assert got.shape == (1, 8, 8)
        np.testing.assert_allclose(got[0], model.predict(val.images[i:i + 1], val.joints[i:i + 1])[0],
                                   rtol=1e-4, atol=1e-4)
    with tarfile.open(tar) as t:
        assert sorted(t.getnames()) == ["model.onnx", "policy.toml"]


def test_the_served_model_computes_what_the_onnx_export_does(trained):
    """``bc.Policy`` (the saved ``model.npz``, as ``serve-policy --model`` and an openpi server
    serve it) on the remote contract's observation: the same actions as the exported graph."""
    model, val, tar = trained
    ref = ReferenceEvaluator(str(tar.parent / "model.onnx"))
    served = bc.Policy(tar.parent / "model.npz")
    assert served.metadata["task"] == TASK and served.metadata["image"] == [24, 32, 3]
    for i in [0, len(val) // 2, len(val) - 1]:
        obs = {bc.IMAGE_KEY: val.images[i], bc.JOINTS_KEY: val.joints[i]}
        got = served.infer(obs)["actions"]
        assert got.shape == (8, 8) and got.dtype == np.float32
        (want,) = ref.run(None, {"image": bc.image_vector(val.images[i:i + 1]).reshape(1, 3, 24, 32),
                                 "joints": val.joints[i:i + 1]})
        np.testing.assert_array_equal(got, want[0])
    with pytest.raises(ValueError, match=r"uint8 \[24, 32, 3\]"):
        served.infer({bc.IMAGE_KEY: np.zeros((24, 32, 3), np.float32), bc.JOINTS_KEY: val.joints[0]})
    manifest = bc.remote_manifest_toml(model.config)
    assert "agent = true" in manifest and 'resize = "stretch"' in manifest and "horizon = 8" in manifest


def test_a_pooled_model_exports_its_pooling(release_dir, tmp_path):
    cfg = bc.Config(task=TASK, width=64, height=48, pool=4, epochs=1)
    model, val = bc.train(Release(release_dir), cfg, max_steps=5, log=lambda *_: None)
    ref = ReferenceEvaluator(str(bc.export_onnx(model, tmp_path / "m.onnx")))
    image = (val.images[:1].astype(np.float32) / 255).transpose(0, 3, 1, 2)
    (got,) = ref.run(None, {"image": image, "joints": val.joints[:1]})
    np.testing.assert_allclose(got[0], model.predict(val.images[:1], val.joints[:1])[0], rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("learner", ["bc", "vinn"])
def test_train_writes_the_package_and_the_model_to_serve(client, release_dir, tmp_path, capsys, learner):
    out = tmp_path / learner
    assert cli.main(["train", "--learner", learner, "--release", str(release_dir), "--task", TASK, "--out", str(out),
                     "--epochs", "1", "--max-steps", "2"]) == 0
    printed = capsys.readouterr().out
    assert f"package: {out / 'policy.tar'}" in printed and f"--model {out / 'model.npz'}" in printed, printed
    assert {p.name for p in out.iterdir()} >= {"model.onnx", "policy.toml", "policy.tar", "model.npz", "served.tar",
                                               "training.json"}
    with tarfile.open(out / "served.tar") as t:
        assert t.getnames() == ["policy.toml"]
    # The agent's package passes the portal's contract check (nothing to reach until it runs).
    check = client.validate(out / "served.tar", TASK)
    assert check["valid"] and check["manifest"]["remote"]["agent"] is True, check
    assert learners.learner_of(out / "model.npz") == learner
    assert json.loads((out / "training.json").read_text())["learner"] == learner
    assert learners.policy(out / "model.npz").infer(
        {bc.IMAGE_KEY: np.zeros((24, 32, 3), np.uint8), bc.JOINTS_KEY: np.zeros(7, np.float32)})["actions"].shape == (8, 8)


@pytest.fixture(scope="module")
def neighbours(release_dir, tmp_path_factory):
    model, val = vinn.fit(Release(release_dir), vinn.Config(task=TASK, images="mcap"), log=lambda *_: None)
    return model, val, vinn.export_package(model, tmp_path_factory.mktemp("vinn"))


def test_the_nearest_neighbour_learner_exports_what_it_serves(neighbours, release_dir):
    """TOTO's second baseline: its ONNX graph (a distance, TopK, Gather and weighted sum) and the
    served model give the same actions to the bit, and it acts as its nearest demonstrations did."""
    model, val, tar = neighbours
    onnx_path = tar.parent / "model.onnx"
    onnx.checker.check_model(onnx.load(str(onnx_path)))
    ref = ReferenceEvaluator(str(onnx_path))
    served = learners.policy(tar.parent / "model.npz")
    assert isinstance(served, vinn.Policy) and served.metadata["k"] == 8
    assert len(model.table) == len(np.unique(model.table, axis=0)), "no two rows alike: no ties among the nearest"
    for i in [0, len(val) // 2, len(val) - 1]:
        got = served.infer({bc.IMAGE_KEY: val.images[i], bc.JOINTS_KEY: val.joints[i]})["actions"]
        (want,) = ref.run(None, {"image": bc.image_vector(val.images[i:i + 1]).reshape(1, 3, 24, 32),
                                 "joints": val.joints[i:i + 1]})
        assert got.shape == (8, 8)
        np.testing.assert_array_equal(got, want[0])
    # With one neighbour, a training step's own observation gets exactly what its demonstration
    # commanded from there: its nearest row is itself.
    steps = Release(release_dir).load(split="train", task=TASK, width=32, height=24, images="mcap")
    one = vinn.Policy(dataclasses.replace(model, config=dataclasses.replace(model.config, k=1)))
    for i in [5, len(steps) // 2]:
        z = vinn._embed((model.img_mean, model.basis, model.joint_mean, model.joint_scale),
                        bc.image_vector(steps.images[i:i + 1]), steps.joints[i:i + 1]).astype(np.float32)
        row = np.flatnonzero((model.table == z).all(axis=1))
        assert len(row) == 1
        got = one.infer({bc.IMAGE_KEY: steps.images[i], bc.JOINTS_KEY: steps.joints[i]})["actions"]
        np.testing.assert_array_equal(got.reshape(-1), model.actions[row[0]])
    mse = bc.offline_mse(model, val)
    assert mse is not None and math.isfinite(mse)
    with pytest.raises(ValueError, match="not a behaviour-cloning model"):
        bc.load_model(tar.parent / "model.npz")


def test_validate_asks_the_portal_and_a_broken_export_gets_its_error(client, trained, tmp_path, capsys):
    model, _, tar = trained
    check = client.validate(tar, TASK)
    assert check["valid"] and check["task"] == TASK and check["manifest"]["action"]["mode"] == "delta"

    # The manifest says 64×64 but the model takes 32×24: the portal's own words come back.
    broken = bc.write_package(tar.parent / "model.onnx",
                              bc.manifest_toml(bc.Config(task=TASK, width=64, height=64)), tmp_path / "broken.tar")
    with pytest.raises(ApiError) as e:
        client.validate(broken, TASK)
    assert e.value.status == 422 and e.value.code == "invalid_input"
    assert 'input "image" has shape [1, 3, 24, 32]' in e.value.message, e.value.message
    assert cli.main(["--url", client.url, "--token", client.token, "validate", str(broken), "--task", TASK]) == 1
    assert 'rejected: the package was rejected: input "image" has shape' in capsys.readouterr().err
    # Nor does a dry run of the wrong task pass.
    with pytest.raises(ApiError, match="is for pouring"):
        client.validate(tar, "scooping")
    assert client.submissions() == [], "dry runs store nothing"


def test_submit_and_watch_to_the_score_and_rank(client, trained, capsys):
    model, val, tar = trained
    code = cli.main(["--url", client.url, "--token", client.token, "submit", str(tar), "--task", TASK,
                     "--name", "kit test BC", "--method", "BC", "--representation", "pixels", "--watch"])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "submission " in out and ": finished" in out
    assert out.count("  trial ") == 36, out
    assert "score: mean reward" in out and "train locations:" in out and "test locations:" in out
    assert "rank 1 of 1 on the pouring / panda-sim leaderboard" in out, out
    # The same package again is refused, naming the entry and the flag that enters it anyway.
    entries = len(client.submissions())
    code = cli.main(["--url", client.url, "--token", client.token, "submit", str(tar), "--task", TASK,
                     "--name", "kit test BC again"])
    err = capsys.readouterr().err
    assert code == 1 and "you entered this package on this board already" in err and "--allow-duplicate" in err, err
    assert len(client.submissions()) == entries

    sub = client.submissions()[0]
    status = client.submission(sub["id"])
    assert status["state"] == "finished" and status["results"]["all"]["trials"] == 36
    # A trial's evaluation video seeks: a byte range of a real MP4.
    video = next(tr["video_url"] for tr in status["trials"] if tr.get("video_url"))
    part = client.request("GET", video, ok=(206,), headers={"Range": "bytes=4-11"})
    assert len(part.content) == 8 and part.content[:4] == b"ftyp", part.content
    assert part.headers["Content-Range"].startswith("bytes 4-11/")
    # The portal measures the offline metric on its private set (recorded at the training
    # conditions, in no release), so the kit's own number on the release's validation split is
    # a researcher's estimate of it, on other demonstrations.
    offline = status["offline"]
    assert offline and offline["offline_metric_set"].startswith(f"{TASK}-v"), status
    assert offline["episodes"] >= 1 and offline["queries"] > 0, offline
    assert math.isfinite(offline["mse"]) and offline["mse"] > 0, offline


def _by_position(status: dict) -> dict:
    return {tr["position"]: (tr["state"], tr["reward_g"], tr["success"]) for tr in status["trials"]}


def _entry(client, name: str) -> dict:
    return next(st for st in map(client.submission, (s["id"] for s in client.submissions())) if st["name"] == name)


def _onnx_entry(client) -> dict:
    return _entry(client, "kit test BC")


def test_the_same_model_served_over_openpi_scores_the_same(client, trained, tmp_path, capsys):
    """The trained model served by an openpi-compatible server (``tests/openpi/policy_server.py``
    on openpi-client's own msgpack_numpy, in the Python of ``PORTAL_KIT_OPENPI_PYTHON``) gets
    exactly the ONNX package's rewards on the whole grid: the simulator is deterministic."""
    python = os.environ.get("PORTAL_KIT_OPENPI_PYTHON")
    if not python:
        pytest.skip("PORTAL_KIT_OPENPI_PYTHON: a Python with openpi-client and websockets")
    model, _, tar = trained
    server = Path(__file__).resolve().parents[3] / "tests" / "openpi" / "policy_server.py"
    proc = subprocess.Popen([python, str(server), "--model", str(tar.parent / "model.npz")], stdout=subprocess.PIPE,
                            text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("port "), f"the policy server did not start: {line!r}"
        package = bc.write_remote_package(bc.remote_manifest_toml(model.config, url=f"ws://127.0.0.1:{line.split()[1]}"),
                                          tmp_path / "served.tar")
        check = client.validate(package, TASK)
        assert check["valid"] and check["manifest"]["remote"]["url"].startswith("ws://127.0.0.1:"), check
        code = cli.main(["--url", client.url, "--token", client.token, "submit", str(package), "--task", TASK,
                         "--name", "kit test BC, served", "--method", "BC", "--representation", "pixels", "--watch"])
        out = capsys.readouterr().out
        assert code == 0 and ": finished" in out, out
        served = _entry(client, "kit test BC, served")
    finally:
        proc.kill()
        proc.wait()
    onnx_entry = _onnx_entry(client)
    assert (onnx_entry["policy_kind"], served["policy_kind"]) == ("onnx", "remote")
    assert len(served["trials"]) == 36
    assert _by_position(served) == _by_position(onnx_entry)
    # Not a grid of zeros: trials tell the two apart if anything differs.
    assert len({reward for _, reward, _ in _by_position(served).values()}) > 5, served["trials"]


def _run_some(client, sid: int, at_least: int = 4) -> list[dict]:
    """Waits until ``at_least`` of submission ``sid``'s trials ended, cancels it, returns them."""
    deadline = time.monotonic() + 300
    while True:
        status = client.submission(sid)
        done = [tr for tr in status["trials"] if tr["state"] not in ("queued", "running")]
        if len(done) >= at_least:
            break
        assert time.monotonic() < deadline, f"no trials ran: {status}"
        time.sleep(0.5)
    client.cancel(sid)
    return done


def _agent_matches(client, config, model_npz: Path, onnx: dict, name: str, tmp_path: Path) -> None:
    """Submits ``config``'s agent package, serves ``model_npz`` with ``portal-client serve-policy
    --model`` (it dials out: nothing here is reachable) until a few trials ran, cancels, and
    checks that those of them the ONNX entry ``onnx`` (position → outcome) ran too got its
    rewards."""
    package = bc.write_remote_package(bc.remote_manifest_toml(config), tmp_path / "agent.tar")
    sid = client.submit(package, TASK, name, method="baseline", representation="pixels")["id"]
    assert client.submission(sid)["paused"] == "awaiting_agent"
    agent = subprocess.Popen([sys.executable, "-m", "portal_client.cli", "--url", client.url, "--token", client.token,
                              "serve-policy", str(sid), "--model", str(model_npz)],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        done = _run_some(client, sid)
    finally:
        agent.terminate()
        out, _ = agent.communicate(timeout=30)
    assert f"serving submission #{sid}" in out and "the portal's check passed" in out, out
    both = [tr for tr in done if tr["position"] in onnx]
    assert len(both) >= 2, (done, onnx)
    for tr in both:
        assert (tr["state"], tr["reward_g"], tr["success"]) == onnx[tr["position"]], tr


def test_the_same_model_served_by_the_agent_scores_the_same(client, trained, tmp_path):
    model, _, tar = trained
    onnx = _by_position(_entry(client, "kit test BC"))
    _agent_matches(client, model.config, tar.parent / "model.npz", onnx, "kit test BC, agent", tmp_path)


def test_the_nearest_neighbour_learner_is_evaluated_and_served_alike(client, neighbours, tmp_path):
    """The portal runs the nearest-neighbour graph (tract's TopK, Gather, Softmax in float64),
    and the same model served through the agent gets the same rewards on the same trials."""
    model, _, tar = neighbours
    check = client.validate(tar, TASK)
    assert check["valid"] and check["inference_ms"] > 0, check
    sid = client.submit(tar, TASK, "kit test VINN", method="VINN", representation="pixels")["id"]
    onnx = {tr["position"]: (tr["state"], tr["reward_g"], tr["success"]) for tr in _run_some(client, sid)}
    _agent_matches(client, model.config, tar.parent / "model.npz", onnx, "kit test VINN, agent", tmp_path)


def test_with_s3_every_blob_is_in_the_bucket(portal, client, starter_release):
    """Run with PORTAL_KIT_S3_ENDPOINT (CI's PostgreSQL pass): packages, recordings, videos and
    release files all live in the bucket, none on the server's disk."""
    if not portal.s3:
        pytest.skip("the portal under test keeps its blobs on disk")
    import re

    endpoint, bucket = portal.s3
    keys, token = [], None
    while True:
        params = {"list-type": "2", **({"continuation-token": token} if token else {})}
        listing = requests.get(f"{endpoint}/{bucket}", params=params, timeout=30).text
        keys += re.findall(r"<Key>([^<]+)</Key>", listing)
        token = (re.findall(r"<NextContinuationToken>([^<]+)</NextContinuationToken>", listing) or [None])[0]
        if not token:
            break
    for prefix in ["policies/", "episodes/", "videos/", "datasets/toto-sim/2.0.0/"]:
        assert any(k.startswith(prefix) for k in keys), f"nothing under {prefix} in {keys[:20]}"
    blobs = portal.data_dir / "blobs"
    assert not blobs.exists() or not any(p.is_file() for p in blobs.rglob("*")), "blobs on local disk"


def test_whoami_shows_the_quota(client, capsys):
    assert cli.main(["--url", client.url, "--token", client.token, "whoami"]) == 0
    out = capsys.readouterr().out
    assert "researcher@example.org" in out and "submissions left today" in out, out


def test_errors_are_explained(portal):
    with pytest.raises(NotSignedIn, match="the token was refused"):
        Client(portal.url, "pat_not-a-token", progress=False).me()
    with pytest.raises(NotSignedIn, match="no token is set"):
        Client(portal.url, "", progress=False).me()
    with pytest.raises(ConnectionError, match="cannot reach the portal"):
        Client("http://127.0.0.1:9", "x", retries=1, progress=False).me()


class _Flaky(http.server.BaseHTTPRequestHandler):
    """Answers 503 to the first two requests of a path, then 200."""

    seen: dict[str, int] = {}

    def do_GET(self):
        n = self.seen.get(self.path, 0)
        self.seen[self.path] = n + 1
        body, status = (b'{"error":"try later","code":"unavailable"}', 503) if n < 2 else (b"[]", 200)
        if self.path == "/api/v1/datasets/broken/1.0.0":
            body, status = b"<html>gateway</html>", 500
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Retry-After", "0")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args):
        pass


def test_retries_on_server_errors_and_reports_non_json_errors():
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Flaky)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        c = Client(f"http://127.0.0.1:{server.server_port}", "t", retries=3, progress=False)
        assert c.releases() == []
        assert _Flaky.seen["/api/v1/datasets"] == 3
        with pytest.raises(ApiError) as e:
            c.release("broken", "1.0.0")
        assert e.value.status == 500 and "gateway" in e.value.message
        assert _Flaky.seen["/api/v1/datasets/broken/1.0.0"] == 4, "retried, then reported"
    finally:
        server.shutdown()


def test_the_config_file_holds_the_token_privately(tmp_path, monkeypatch):
    from portal_client import config

    monkeypatch.setenv("PORTAL_CLIENT_CONFIG", str(tmp_path / "c" / "config.toml"))
    monkeypatch.delenv("PORTAL_TOKEN", raising=False)
    monkeypatch.delenv("PORTAL_URL", raising=False)
    path = config.save("http://portal.example:8080", 'pat_"quoted"')
    assert (path.stat().st_mode & 0o777) == 0o600
    s = config.load()
    assert (s.url, s.token) == ("http://portal.example:8080", 'pat_"quoted"')
    monkeypatch.setenv("PORTAL_TOKEN", "pat_env")
    assert config.load().token == "pat_env"
    path.write_text("tokn = 'typo'\n")
    with pytest.raises(ValueError, match="unknown settings"):
        config.load()


def test_a_package_is_streamed_not_read_whole(tmp_path):
    from portal_client.api import _PackageBody

    big = tmp_path / "p.tar"
    big.write_bytes(bytes(range(256)) * (3 << 12))
    body = _PackageBody(big, progress=False)
    out = io.BytesIO()
    while chunk := body.read(64 << 10):
        assert len(chunk) <= 64 << 10
        out.write(chunk)
    assert len(body) == big.stat().st_size and out.getvalue() == big.read_bytes()
    # A retry sends it again from the start.
    body._reset()
    assert body.read(4) == bytes(range(4))


def test_pip_installs_the_kit_from_the_portal(portal, tmp_path):
    """What the get-started page tells a newcomer to run, minus the dependencies (the venv
    running these tests has them). The kit installed is this checkout's, and its version
    names its files."""
    src = Path(__file__).resolve().parents[1] / "src" / "portal_client"
    url = f"{portal.url}/downloads/portal_client.tar.gz"
    out = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps",
                          "--target", str(tmp_path / "site"), url], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    check = subprocess.run([sys.executable, "-c", "import portal_client, sys; print(portal_client.__file__); "
                            "print(portal_client.__version__)"],
                           env={"PYTHONPATH": str(tmp_path / "site"), "PATH": "/usr/bin:/bin"},
                           capture_output=True, text=True, timeout=60)
    assert check.returncode == 0 and str(tmp_path / "site") in check.stdout, check
    version = check.stdout.split()[-1]
    assert re.fullmatch(r"0\.1\.0\+k[0-9a-f]{12}", version), version
    installed = tmp_path / "site" / "portal_client"
    for f in src.glob("*.py"):
        assert (installed / f.name).read_bytes() == f.read_bytes(), f"{f.name} as installed differs"
    assert (tmp_path / "site" / "bin" / "portal-client").exists(), "the command-line entry point is installed"
    # Asking again with the ETag gets 304: caches revalidate instead of keeping an old kit.
    first = requests.get(url, timeout=30)
    assert first.headers["Cache-Control"] == "no-cache" and first.headers["ETag"]
    again = requests.get(url, headers={"If-None-Match": first.headers["ETag"]}, timeout=30)
    assert again.status_code == 304 and not again.content
