"""``topocli active``: next-best-view planning (nearest-neighbour Q-learning) over a backend's
single-view scores, trained on one set's flights and tested on another's (topocli.active)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import click
import numpy as np

from topocli.cli.common import (
    CONFIG_FILE_HELP,
    OVERWRITE_HELP,
    PARAM_HELP,
    device_option,
    gather_params,
    parse_overrides,
    resolve_device_option,
    resolve_sets,
)
from topocli.cli.console import deprecated, info, out, progress_bar
from topocli.core.errors import InputError
from topocli.core.storage import atomic_directory, json_has_schema, write_json_atomic
from topocli.data.native import load_dataset

SCHEMA = "topocli.policy/1"


def _routes(ds, spec, checkpoint, params, seed, sets, device="cpu"):
    """{env id: (graph, [Route, …])} with the backend's scores of every frame of ``sets``."""
    from topocli.active import Route
    from topocli.backends import create_backend

    backend = create_backend(spec, checkpoint=checkpoint, seed=seed, params=params, device=device)
    if backend.temporal:
        raise InputError(
            f"--backend {spec}: active localisation plans from single views; {spec} keeps state "
            "across frames (use a single-view backend, e.g. s2g, netvlad)"
        )
    if backend.needs_training:
        raise InputError(f"--backend {spec}: needs a --checkpoint (it is trainable)")
    seqs = ds.sequences(sets)
    by_env: dict = {}
    for s in seqs:
        by_env.setdefault(s.env_id, []).append(s)
    envs = {}
    with progress_bar(f"scores of {spec}", sum(len(s) for s in seqs)) as advance:
        for env_id, env_seqs in by_env.items():
            graph = ds.env_of(env_seqs[0]).graph
            backend.prepare(graph)
            routes = []
            for s in env_seqs:
                if any(r.pose is None for r in s.records):
                    raise InputError(f"{s.root}: active localisation needs a pose for every frame")
                backend.reset()
                scores = []
                for frame in s.frames(backend.modalities):
                    scores.append(backend.step(frame).scores)
                    advance()
                routes.append(
                    Route(
                        poses=np.array([r.pose for r in s.records], dtype=np.float64),
                        scores=np.stack(scores),
                        gt_macro=np.asarray(s.gt_macro),
                    )
                )
            envs[env_id] = (graph, routes)
    return envs


@click.group("active")
def active_group() -> None:
    """Active localisation: learn where to move next (next-best view) and test it."""


@active_group.command("train")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--backend", "spec", default="s2g", show_default=True, help="Single-view backend.")
@click.option("--checkpoint", type=click.Path(path_type=Path), default=None)
@click.option("--set", "split", default="test", show_default=True, help="Flights to learn on.")
@click.option("--param", "params", multiple=True, help=PARAM_HELP + " The planner: active.KEY.")
@click.option("--config", "config", multiple=True, metavar="FILE.toml", help=CONFIG_FILE_HELP)
@click.option("--out", "out_dir", type=click.Path(path_type=Path), required=True)
@click.option("--overwrite", is_flag=True, help=OVERWRITE_HELP)
@click.option("--seed", type=int, default=0, show_default=True)
@device_option
def active_train_cmd(
    dataset, spec, checkpoint, split, params, config, out_dir, overwrite, seed, device
):
    """Learn a next-best-view planner on the flights of --set (one per environment)."""
    device = resolve_device_option(device)
    from safetensors.numpy import save_file

    from topocli.active import ActiveConfig, Environment, train_planner
    from topocli.api import config_from_dict
    from topocli.backends import validate_params, validate_spec

    legacy = [c for c in config if "=" in c and not c.lower().endswith(".toml")]
    files = [Path(c) for c in config if c not in legacy]
    if len(files) > 1:
        raise InputError("--config: give one TOML file")
    params_, from_file = gather_params(params, files[0] if files else None)
    if legacy:
        deprecated(
            "active train --config KEY=VALUE is now --param active.KEY=VALUE (--config names a "
            "TOML file); the old form goes in the next release"
        )
        params_.setdefault("active", {}).update(parse_overrides(tuple(legacy), "--config"))
    validate_spec(spec)
    params_ = validate_params(params_, [spec], extra={"active": ActiveConfig}, optional=from_file)
    cfg = config_from_dict(ActiveConfig, params_.pop("active", {}), "--param active")
    ds = load_dataset(dataset)
    split = resolve_sets(ds, [split])[0]
    from topocli.core.storage import check_replaceable

    check_replaceable(
        out_dir, overwrite, reading=(Path(ds.root),), command="active train", protect_data=True
    )
    envs = _routes(ds, spec, checkpoint, params_, seed, [split], device)
    per_env = cfg.episodes
    info(f"active: {per_env} training episodes in each of {len(envs)} environments")
    arrays, meta = {}, {}
    rng = np.random.default_rng(seed)
    for env_id, (graph, routes) in envs.items():
        q = train_planner(Environment(graph, routes, cfg), per_env, rng)
        arrays[f"{env_id}/states"] = np.ascontiguousarray(q.states)
        arrays[f"{env_id}/q"] = np.ascontiguousarray(q.q)
        meta[env_id] = {"anchors": len(q.states), "places": graph.n_macro}
    from topocli.data.native import dataset_fingerprint

    with atomic_directory(out_dir, overwrite, (Path(ds.root),), "active train", True) as tmp:
        write_json_atomic(
            tmp / "policy.json",
            {
                "schema": SCHEMA,
                "backend": spec,
                "checkpoint": str(checkpoint) if checkpoint else None,
                "params": params_,
                "set": split,
                "seed": seed,
                "config": dataclasses.asdict(cfg),
                "dataset": ds.name,
                "dataset_fingerprint": dataset_fingerprint(ds.root),
                "environments": meta,
            },
        )
        save_file(arrays, str(tmp / "policy.safetensors"))
    out.print(f"wrote policy {out_dir} ({len(envs)} environments, {per_env} episodes each)")


def is_policy(path: Path) -> bool:
    return json_has_schema(path / "policy.json", SCHEMA)


def load_policy(path: Path) -> tuple[dict, dict]:
    from safetensors import SafetensorError
    from safetensors.numpy import load_file

    pfile = path / "policy.json"
    if not is_policy(path):
        raise InputError(f"{pfile}: not a topocli policy (run `topocli active train` first)")
    from topocli.core.storage import read_json

    doc = read_json(pfile, InputError, "policy")
    try:
        arrays = load_file(str(path / "policy.safetensors"))
    except (SafetensorError, OSError) as exc:
        raise InputError(f"{path / 'policy.safetensors'}: unreadable policy ({exc})") from None
    return doc, arrays


@active_group.command("eval")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--policy", "policy_dir", type=click.Path(path_type=Path), required=True)
@click.option("--set", "split", default="test-night", show_default=True, help="Flights to test on.")
@click.option("--out", "out_path", type=click.Path(path_type=Path), default=None, help="JSON.")
@click.option("--overwrite", is_flag=True, help="Replace an existing --out file.")
@click.option("--seed", type=int, default=0, show_default=True)
@device_option
def active_eval_cmd(dataset, policy_dir, split, out_path, overwrite, seed, device):
    """Top-1 accuracy of random actions (VPR) and of the planner (VPR + NBV) on --set."""
    from topocli.active import NNQ, ActiveConfig, Environment, evaluate
    from topocli.api import config_from_dict
    from topocli.core.storage import check_replaceable_file
    from topocli.eval.metrics import paired_difference

    if out_path is not None:
        check_replaceable_file(out_path, overwrite, (Path(dataset),))
    doc, arrays = load_policy(policy_dir)
    cfg = config_from_dict(ActiveConfig, doc["config"], str(policy_dir / "policy.json"))
    ds = load_dataset(dataset)
    split = resolve_sets(ds, [split])[0]
    device = resolve_device_option(device)
    envs = _routes(
        ds, doc["backend"], doc["checkpoint"], doc["params"], doc["seed"], [split], device
    )
    missing = sorted(set(envs) - set(doc["environments"]))
    if missing:
        raise InputError(
            f"{policy_dir}: no planner for environment {missing[0]} of set {split!r} (it was "
            f"trained on set {doc['set']!r})"
        )
    per_env = cfg.test_episodes
    rows: dict = {"VPR (random actions)": [], "VPR + NBV": []}
    per_env_out = {}
    for env_id, (graph, routes) in envs.items():
        q = NNQ(graph.n_macro, cfg.actions, cfg.k, cfg.alpha, cfg.gamma)
        q.states, q.q = arrays[f"{env_id}/states"], arrays[f"{env_id}/q"].astype(np.float64)
        env = Environment(graph, routes, cfg)
        res = evaluate(
            env,
            {
                "VPR (random actions)": lambda s, g: int(g.integers(cfg.actions)),
                "VPR + NBV": lambda s, g, q=q: q.act(s, g, 0.0),
            },
            per_env,
            seed,
        )
        for name, r in res.items():
            rows[name].append(r)
        per_env_out[env_id] = {
            n: {k: v for k, v in r.items() if k != "hits"} for n, r in res.items()
        }
    summary = {}
    for name, rs in rows.items():
        summary[name] = {
            "top1": float(np.mean([r["top1"] for r in rs])),
            "top1_final": float(np.mean([r["top1_final"] for r in rs])),
            "metres": float(np.mean([r["metres"] for r in rs])),
        }
    paired = paired_difference(
        [r["hits"] for r in rows["VPR + NBV"]], [r["hits"] for r in rows["VPR (random actions)"]]
    )
    out.print(
        f"active localisation on {split} ({len(envs)} environments, {per_env} episodes each, "
        f"{cfg.views} views; planner trained on {doc['set']} with {doc['backend']})"
    )
    out.print("| planner | top-1 (every view) | top-1 (last view) | metres per episode |")
    out.print("|---|---:|---:|---:|")
    for name, s in summary.items():
        out.print(f"| {name} | {s['top1']:.3f} | {s['top1_final']:.3f} | {s['metres']:.1f} |")
    out.print(
        f"NBV − random: {paired['diff']:+.3f} (95 % interval {paired['ci_low']:+.3f} … "
        f"{paired['ci_high']:+.3f}, McNemar p {paired['p_mcnemar']:.2g})"
    )
    if out_path is not None:
        write_json_atomic(
            out_path,
            {
                "schema": "topocli.active-results/1",
                "set": split,
                "policy": doc,
                "summary": summary,
                "paired": paired,
                "environments": per_env_out,
            },
        )


COMMANDS = [active_group]
