"""``portal-client``: the starter kit's command line (``portal-client --help``)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from . import __version__
from . import config as settings
from .api import ApiError, Client


def _client(args) -> Client:
    return Client(args.url, args.token)


def cmd_login(args) -> int:
    token = args.token
    if not token or token == "-":
        token = sys.stdin.readline().strip()
    client = Client(args.url, token)
    me = client.me()
    path = settings.save(client.url, token)
    print(f"signed in to {client.url} as {me['email']} ({me['role']}); saved to {path}")
    return 0


def cmd_whoami(args) -> int:
    me = _client(args).me()
    print(f"{me['display_name']} <{me['email']}>, {me['role']}")
    q = me.get("quota")
    if q:
        line = (f"{q['remaining_today']} of {q['per_day']} submissions left today; "
                f"{q['active']} of {q['concurrent']} queued or running")
        print(line + (f"; the next one is possible at {q['next_at']}" if q.get("next_at") else ""))
    elif "quota" in me:
        print("no submission limits (admin)")
    return 0


def cmd_datasets(args) -> int:
    from .datasets import published

    client = _client(args)
    rows = published(client)
    if not rows:
        print("no published releases yet")
    for r in rows:
        tasks = ", ".join(f"{s['task']} {s['episodes']} ({s['train']} train / {s['validation']} validation)"
                          for s in r.get("stats", []))
        print(f"{r['name']} {r['version']}  {r['license']}  {r['episodes']} episodes  "
              f"{r['bytes'] / 1e6:.1f} MB  {tasks}")
    return 0


def cmd_download(args) -> int:
    from .datasets import download

    dest = Path(args.dest or f"{args.name}-{args.version}")
    include = ["lerobot/", "README.md"] if args.lerobot_only else None
    download(_client(args), args.name, args.version, dest, include=include)
    print(f"downloaded {args.name} {args.version} to {dest} (every file matches the manifest's SHA-256)")
    return 0


def cmd_train(args) -> int:
    from . import bc
    from .loader import Release

    release = Release(args.release)
    if args.learner == "vinn":
        from . import vinn

        cfg = vinn.Config(task=args.task, width=args.width, height=args.height, chunk=args.chunk, rate_hz=args.rate_hz,
                          pool=args.pool, k=args.k, components=args.components, joint_weight=args.joint_weight,
                          images=args.images, seed=args.seed)
        model, val = vinn.fit(release, cfg)
        tar = vinn.export_package(model, args.out)
    else:
        cfg = bc.Config(task=args.task, width=args.width, height=args.height, chunk=args.chunk, rate_hz=args.rate_hz,
                        hidden=args.hidden, epochs=args.epochs, joint_noise=args.joint_noise,
                        image_noise=args.image_noise, color_jitter=args.color_jitter, pool=args.pool,
                        images=args.images, seed=args.seed)
        model, val = bc.train(release, cfg, max_steps=args.max_steps)
        tar = bc.export_package(model, args.out)
    mse = bc.offline_mse(model, val) if len(val) else None
    served = bc.write_remote_package(bc.remote_manifest_toml(cfg), Path(args.out) / "served.tar")
    bc.save_report(model, Path(args.out) / "training.json", learner=args.learner, offline_mse=mse,
                   release=str(release.root), train_episodes=len(release.select("train", args.task)),
                   validation_episodes=len(release.select("validation", args.task)))
    print(f"offline MSE on the validation split: {mse:.5f} rad²" if mse is not None else "no validation split")
    print(f"package: {tar}")
    print(f"or serve the same model yourself: submit {served}, then portal-client serve-policy <id> "
          f"--model {Path(args.out) / 'model.npz'}")
    return 0


def cmd_validate(args) -> int:
    client = _client(args)
    try:
        check = client.validate(args.package, args.task, args.cell_class or "")
    except ApiError as e:
        if e.status == 422:
            print(f"rejected: {e.message}", file=sys.stderr)
            return 1
        raise
    m = check["manifest"]
    if "remote" in m:
        # A policy its owner serves (format 2): the round trip, each camera's size, the horizon.
        images = ", ".join(f"{name} {i['width']}×{i['height']}" for name, i in m["observation"]["images"].items())
        if m["remote"].get("agent"):
            print(f"valid for {check['task']} on {check['cell_class']}: images {images}, {m['action']['horizon']} of each chunk of "
                  f"{m['action']['chunk']} at {m['action']['rate_hz']} Hz; served by an agent, so the portal checks it over the "
                  f"network when `portal-client serve-policy <id>` first connects (nothing was stored)")
            return 0
        print(f"valid for {check['task']} on {check['cell_class']}: median round trip {check['inference_ms']:.2f} ms, "
              f"images {images}, {m['action']['horizon']} of each chunk of {m['action']['chunk']} "
              f"at {m['action']['rate_hz']} Hz (nothing was stored)")
        return 0
    print(f"valid for {check['task']} on {check['cell_class']}: median inference {check['inference_ms']:.2f} ms, "
          f"image {m['observation']['image']['width']}×{m['observation']['image']['height']}, "
          f"chunk {m['action']['chunk']} at {m['action']['rate_hz']} Hz (nothing was stored)")
    return 0


def cmd_serve_policy(args) -> int:
    import asyncio

    from . import agent

    client = _client(args)
    if not client.token:
        raise ValueError("serve-policy needs your API token: portal-client login, or --token")
    if args.model:
        from . import learners

        policy = learners.policy(args.model)
    else:
        policy = agent.load_policy(args.policy) if args.policy else None
    try:
        asyncio.run(agent.serve(client.url, client.token, args.id, policy=policy, forward=args.forward,
                                log=lambda m: print(m, flush=True)))
    except SystemExit as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


def cmd_submit(args) -> int:
    client = _client(args)
    created = client.submit(args.package, args.task, args.name, method=args.method,
                            representation=args.representation, description=args.description,
                            paper_url=args.paper_url, code_url=args.code_url, anonymous=args.anonymous,
                            cell_class=args.cell_class or "", private=args.private,
                            allow_duplicate=args.allow_duplicate)
    print(f"submission {created['id']} is {created['state']}: {client.url}{created['url']}")
    if args.watch:
        return watch(client, created["id"])
    return 0


def cmd_watch(args) -> int:
    return watch(_client(args), args.id)


def interval(stats: dict) -> tuple[float, float] | None:
    """The 95 % interval of the mean reward as the portal computes it (Student's t), the one
    its board ranks by and shows."""
    lo, hi = stats.get("reward_ci_low"), stats.get("reward_ci_high")
    return None if lo is None or hi is None else (lo, hi)


def describe(stats: dict) -> str:
    if not stats.get("trials"):
        return "no trials yet"
    ci = interval(stats)
    text = f"mean reward {stats['reward_mean']:.1f} g"
    if ci:
        text += f" (95 % CI {ci[0]:.1f}–{ci[1]:.1f})"
    text += f", success {stats['successes']}/{stats['trials']}"
    if stats.get("success_ci_low") is not None:
        text += f" (Wilson {stats['success_ci_low'] * 100:.0f}–{stats['success_ci_high'] * 100:.0f} %)"
    return text


def watch(client: Client, submission_id: int, out=print) -> int:
    """Follows a submission's live state, printing each trial as it ends, then its score and
    rank. Returns 0 when it finished."""
    seen: set[int] = set()
    last_state = None
    status: dict = {}
    for status in client.events(submission_id):
        if status["state"] != last_state and status["state"] in ("validating", "queued", "running"):
            extra = ""
            if status.get("queue_position") is not None and status["state"] == "queued":
                extra = f" ({status['queue_position']} trials ahead)"
            out(f"submission {submission_id}: {status['state']}{extra}")
            last_state = status["state"]
        for tr in status.get("trials", []):
            if tr["id"] in seen or tr["state"] in ("queued", "running"):
                continue
            seen.add(tr["id"])
            reward = f"{tr['reward_g']:.1f} g" if tr.get("reward_g") is not None else "-"
            if tr["state"] == "finished":
                outcome = "success" if tr.get("success") else "no success"
                if not tr.get("success") and status.get("success_threshold_g"):
                    outcome += f" (needs > {status['success_threshold_g']:g} g)"
            else:
                outcome = tr["state"].replace("_", " ")
            if tr.get("cause"):
                outcome += f" ({tr['cause'].replace('_', ' ')})"
            out(f"  trial {len(seen):>2}/{len(status['trials'])}  #{tr['position']:<2} {tr['split']:<5} "
                f"{tr['target']}/{tr['material']}/{tr['location']}  {reward}  {outcome}")
    state = status.get("state")
    if state != "finished":
        out(f"submission {submission_id} ended {state}")
        return 1
    r = status["results"]
    out(f"submission {submission_id}: finished")
    out(f"score: {describe(r['all'])}")
    out(f"  train locations: {describe(r['train'])}")
    out(f"  test locations:  {describe(r['test'])}")
    if status.get("offline"):
        out(f"  offline MSE {status['offline']['mse']:.5f} rad² on {status['offline']['offline_metric_set']}")
    row, board = rank_of(client, status)
    if row:
        out(f"rank {row['rank']} of {len(board['rows'])} on the {status['task']} / {board['cell_class']} leaderboard: "
            f"{client.url}/leaderboard/{status['task']}")
    return 0


def rank_of(client: Client, status: dict, wait_s: float = 30.0):
    """The submission's leaderboard row (boards are rebuilt moments after a result)."""
    deadline = time.monotonic() + wait_s
    while True:
        board = client.leaderboard(status["task"], status.get("cell_class", ""))
        row = next((r for r in board["rows"] if r["submission_id"] == status["id"]), None)
        if row or time.monotonic() > deadline:
            return row, board
        time.sleep(1)


def cmd_leaderboard(args) -> int:
    board = _client(args).leaderboard(args.task, args.cell_class or "")
    print(f"{board['task']} on {board['cell_class']}: {len(board['rows'])} entries")
    for r in board["rows"]:
        who = r["submitter"] or "anonymous"
        ci = interval(r)
        ci_text = f" ({ci[0]:.1f}–{ci[1]:.1f})" if ci else ""
        print(f"{r['rank']:>3}  {r['name'][:40]:<40} {who[:20]:<20} {r['reward_mean'] or 0:6.1f} g{ci_text}  "
              f"success {(r['success_rate'] or 0) * 100:3.0f} %  n={r['trials']}")
    return 0


class _Defaults(argparse.ArgumentDefaultsHelpFormatter):
    """Says each option's default, but not of what has none or must be given."""

    def _get_help_string(self, action):
        if action.default is None or action.required:
            return action.help
        return super()._get_help_string(action)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="portal-client", description="The Robot Benchmark Portal starter kit: download a release, train offline, validate, submit, watch.")
    p.add_argument("--version", action="version", version=f"portal-client {__version__}")
    p.add_argument("--url", help="the portal's address (default: PORTAL_URL, the config file, "
                                 f"or {settings.DEFAULT_URL})")
    p.add_argument("--token", help="an API token (default: PORTAL_TOKEN or the config file)")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("login", help="check a token and save it with the URL in the config file")
    s.add_argument("token_arg", nargs="?", metavar="TOKEN", help="the token; '-' or nothing reads it from stdin")
    s.set_defaults(func=lambda a: cmd_login(_merge_token(a)))

    sub.add_parser("whoami", help="the account of the token").set_defaults(func=cmd_whoami)
    sub.add_parser("datasets", help="list published dataset releases").set_defaults(func=cmd_datasets)

    s = sub.add_parser("download", help="download a release, resumable, checksums verified")
    s.add_argument("name")
    s.add_argument("version")
    s.add_argument("--dest", help="directory (default: NAME-VERSION)")
    s.add_argument("--lerobot-only", action="store_true", help="skip the MCAP masters")
    s.set_defaults(func=cmd_download)

    s = sub.add_parser("train", help="train a baseline (behaviour cloning or nearest neighbours) and export a package",
                       formatter_class=_Defaults)
    s.add_argument("--learner", choices=["bc", "vinn"], default="bc",
                   help="bc: an MLP trained by behaviour cloning; vinn: the k nearest demonstration steps vote (TOTO's VINN)")
    s.add_argument("--release", required=True, help="a downloaded release directory")
    s.add_argument("--task", required=True, choices=["scooping", "pouring"], help="the task to learn")
    s.add_argument("--out", required=True, help="directory for model.onnx, policy.toml, policy.tar, model.npz, served.tar")
    s.add_argument("--epochs", type=int, default=bc_default("epochs"), help="bc: passes over the training split")
    s.add_argument("--max-steps", type=int, help="stop after this many gradient steps (a smoke test)")
    s.add_argument("--width", type=int, default=bc_default("width"), help="the camera image's width the model sees (pixels)")
    s.add_argument("--height", type=int, default=bc_default("height"), help="the camera image's height the model sees (pixels)")
    s.add_argument("--chunk", type=int, default=bc_default("chunk"), help="actions per query")
    s.add_argument("--rate-hz", type=int, default=bc_default("rate_hz"), help="how often the chunk's actions follow each other")
    s.add_argument("--hidden", type=int, default=bc_default("hidden"), help="bc: units per hidden layer")
    s.add_argument("--joint-noise", type=float, default=bc_default("joint_noise"),
                   help="noise (rad) on the input joints in training, targets unchanged")
    s.add_argument("--image-noise", type=float, default=bc_default("image_noise"),
                   help="pixel noise (0..255) in training, for robustness to compression")
    s.add_argument("--color-jitter", type=float, default=bc_default("color_jitter"),
                   help="random contrast and brightness in training (0.1 = ±10 %%)")
    s.add_argument("--images", choices=["video", "mcap"], default=bc_default("images"),
                   help="train on the export's videos or the MCAP masters' camera frames")
    s.add_argument("--pool", type=int, default=bc_default("pool"), help="average pool × pool pixel blocks first")
    s.add_argument("--k", type=int, default=vinn_default("k"), help="vinn: neighbours that vote")
    s.add_argument("--components", type=int, default=vinn_default("components"),
                   help="vinn: principal components of the image in the embedding")
    s.add_argument("--joint-weight", type=float, default=vinn_default("joint_weight"),
                   help="vinn: how much the joints count in the embedding against the image")
    s.add_argument("--seed", type=int, default=0, help="of the random draws (bc: initial weights and batches; vinn: the images its embedding is fitted on)")
    s.set_defaults(func=cmd_train)

    s = sub.add_parser("validate", help="run the portal's upload checks on a package; stores nothing")
    s.add_argument("package")
    s.add_argument("--task", required=True)
    s.add_argument("--cell-class")
    s.set_defaults(func=cmd_validate)

    s = sub.add_parser("submit", help="submit a package for evaluation")
    s.add_argument("package")
    s.add_argument("--task", required=True)
    s.add_argument("--name", required=True)
    s.add_argument("--method", default="")
    s.add_argument("--representation", default="")
    s.add_argument("--description", default="")
    s.add_argument("--paper-url", default="")
    s.add_argument("--code-url", default="")
    s.add_argument("--anonymous", action="store_true")
    s.add_argument("--private", action="store_true",
                   help="rank it on a board only you (and admins) see; public entries show their trials to everyone")
    s.add_argument("--cell-class")
    s.add_argument("--allow-duplicate", action="store_true",
                   help="enter a package you entered on this board already as a new entry (it counts against your quota)")
    s.add_argument("--watch", action="store_true", help="follow it until it ends")
    s.set_defaults(func=cmd_submit)

    s = sub.add_parser("watch", help="follow a submission's trials to its score and rank")
    s.add_argument("id", type=int)
    s.set_defaults(func=cmd_watch)

    s = sub.add_parser(
        "serve-policy",
        help="serve a policy to the portal from here, dialing out (agent = true in policy.toml)",
        description="Serve submission ID's policy (policy.toml: [remote] agent = true) from this machine. "
                    "The agent dials out to the portal, so nothing here needs to be reachable; the portal "
                    "relays each trial's observations to it and its actions back. Give a Python object "
                    "with infer(obs) -> dict (--policy) or a local openpi-compatible server (--forward).",
    )
    s.add_argument("id", type=int, help="the submission to serve")
    how = s.add_mutually_exclusive_group(required=True)
    how.add_argument("--policy", metavar="FILE.py:NAME|MODULE:NAME", help="an object (or class) with infer(obs) -> dict")
    how.add_argument("--model", metavar="MODEL.npz", help="a model portal-client train saved (model.npz, BC or nearest neighbours)")
    how.add_argument("--forward", metavar="WS_URL", help="a local openpi-compatible server, e.g. ws://127.0.0.1:8000")
    s.set_defaults(func=cmd_serve_policy)

    s = sub.add_parser("leaderboard", help="a task's leaderboard")
    s.add_argument("task")
    s.add_argument("--cell-class")
    s.set_defaults(func=cmd_leaderboard)
    return p


def vinn_default(name: str):
    from .vinn import Config

    return getattr(Config(task="pouring"), name)


def bc_default(name: str):
    from .bc import Config

    return getattr(Config(task="pouring"), name)


def _merge_token(args):
    args.token = args.token_arg or args.token
    return args


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        return args.func(args)
    except ApiError as e:
        print(f"error: {e.message} (HTTP {e.status})", file=sys.stderr)
        return 1
    except (ConnectionError, FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
