"""The `dronekt` command: one subcommand per phase, plus datasets, visualisation and benchmarks."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from dronekt.pipeline.config import (
    LR_SCHEDULES,
    PRESETS,
    SENSORS,
    TASKS,
    WORKERS,
    PretrainConfig,
)
from dronekt.pipeline.errors import ConfigError, DronektError


def _bench(args: argparse.Namespace) -> None:
    from dronekt.pipeline import bench

    if args.what == "env":
        results = bench.bench_env(args.config, args.steps)
    elif args.what == "collect":
        results = bench.bench_collect(args.source or "runs/source/navigation-default-s0", args.episodes,
                                      ray=args.ray)
    elif args.what == "pretrain":
        results = bench.bench_pretrain(args.dataset or "datasets/navigation-default")
    elif args.what == "ppo":
        results = bench.bench_ppo(args.task, args.config)
    else:
        results = bench.bench_viz(args.dataset or "datasets/navigation-default")
    bench.print_table(results, args.json)


def _field_overrides(pairs: list[str], cls: type, flag: str) -> dict:
    """`--set room_size=8 n_pillars=4` -> {"room_size": 8.0, "n_pillars": 4}, typed by the dataclass's
    defaults (int, float or bool; `none` where a field may be None, e.g. `--ppo target_kl=none`)."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or key not in fields:
            raise ConfigError(f"{flag} {pair!r}: expected FIELD=VALUE with FIELD one of {sorted(fields)}")
        default, optional = fields[key].default, "None" in str(fields[key].type)
        kind = float if default is None else type(default)
        if optional and value.lower() == "none":
            out[key] = None
        elif kind is bool:
            if value.lower() not in ("true", "false"):
                raise ConfigError(f"{flag} {pair!r}: {key} takes true or false, got {value!r}")
            out[key] = value.lower() == "true"
        else:
            try:
                out[key] = kind(value)
            except ValueError:
                raise ConfigError(f"{flag} {pair!r}: {key} takes a {kind.__name__}"
                                 f"{' or none' if optional else ''}, got {value!r}") from None
    return out


def _world_overrides(pairs: list[str]) -> dict:
    from dronekt.pipeline.config import EnvConfig

    return _field_overrides(pairs, EnvConfig, "--set")


def _ppo_overrides(pairs: list[str]) -> dict:
    from dronekt.pipeline.config import PPOConfig

    return _field_overrides(pairs, PPOConfig, "--ppo")


def _train(args: argparse.Namespace) -> None:
    from dronekt.pipeline.config import env_config, ppo_config
    from dronekt.pipeline.train import train

    # replace(), not ppo_config(), takes --ppo: ppo_config drops None (an unset flag), --ppo target_kl=none is not
    ppo = dataclasses.replace(ppo_config(args.config, max_steps=args.max_steps, n_envs=args.workers),
                              **_ppo_overrides(args.ppo))
    kind = "source" if args.task == "navigation" else "baseline"
    out = args.out or f"runs/{kind}/{args.task}-{args.config}-s{args.seed}"
    world = env_config(args.config, **_world_overrides(args.set))
    result = train(args.task, args.seed, out, world, ppo, arch=args.arch,
                   progress_bar=not args.no_progress and sys.stdout.isatty(), device=args.device,
                   overwrite=args.overwrite, resume=args.resume, checkpoint_every=args.checkpoint_every)
    s = result.summary
    print(f"{args.task} seed {args.seed}: {'converged' if s['converged'] else 'NOT converged'} after "
          f"{s['timesteps']} steps, {s['iterations']} iterations, {s['wall_seconds']:.0f} s -> {result.run_dir}")


def _evaluate(args: argparse.Namespace) -> None:
    import json
    from collections import Counter

    from dronekt.pipeline.train import evaluate, load_agent

    if args.temperature != 1.0 and args.log:  # evaluate() refuses it with --deterministic
        raise ConfigError("evaluate --temperature does not go with --log, which flies the policy as collect does")
    model, meta = load_agent(args.checkpoint, args.task, device=args.device)
    if args.log:  # the same flights, logged as a dataset
        from dronekt.pipeline.collect import collect

        manifest = collect(args.checkpoint, args.episodes, args.log, workers=1, deterministic=args.deterministic,
                           kind="eval")
        eps = manifest["episodes"]
        result = {"success_rate": manifest["success_rate"], "mean_return": sum(e["return"] for e in eps) / len(eps),
                  "mean_length": manifest["counts"]["steps"] / len(eps), "episodes": len(eps),
                  "deterministic": args.deterministic, "log": args.log,
                  "outcomes": dict(sorted(Counter(e["outcome"] for e in eps).items()))}
    else:
        result = evaluate(model, meta, args.episodes, args.deterministic, temperature=args.temperature)
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{meta['task']}: success rate {result['success_rate']:.1%} over {args.episodes} episodes, "
              f"mean return {result['mean_return']:.2f}, mean length {result['mean_length']:.1f}"
              + (f"; outcomes {result['outcomes']}" if "outcomes" in result else ""))


def _collect(args: argparse.Namespace) -> None:
    from dronekt.pipeline.collect import collect
    from dronekt.pipeline.config import env_config

    cfg = env_config(args.config) if args.config else None
    m = collect(args.source, args.episodes, args.out, workers=args.workers, seed=args.seed, resume=args.resume,
                env_cfg=cfg, progress=not args.no_progress and sys.stderr.isatty(), actor=args.actor,
                round_index=args.round, ray=args.ray)
    print(f"{args.out}: {m['counts']['episodes']} episodes, {m['counts']['steps']} steps, success rate "
          f"{m['success_rate']:.1%}, {m['bytes'] / 1e6:.1f} MB, {m['collect_seconds']:.1f} s")


def _dataset(args: argparse.Namespace) -> None:
    from dronekt.pipeline.dataset import Dataset, export_npz

    ds = Dataset(args.path)
    m = ds.manifest
    if args.action == "info":
        lengths = [e.length for e in ds.episodes]
        damaged = ds.size_problems()
        state = ("complete" if m.get("complete") else "INCOMPLETE") + (
            f", DAMAGED: {'; '.join(damaged)}" if damaged else "; shard sizes match (checksums: `dataset validate`)")
        print(f"dataset {ds.root} (format {m['format_version']}, {m.get('kind', 'collect')}, {state})")
        print(f"  episodes {len(ds.episodes)}, steps {len(ds)}, shards {len(ds.shards)}, "
              f"{m['bytes'] / 1e6:.1f} MB, success rate {m['success_rate']:.1%}")
        if lengths:
            print(f"  episode length mean {sum(lengths) / len(lengths):.1f}, min {min(lengths)}, max {max(lengths)}")
        print(f"  views {', '.join(ds.views)} ({ds.env_config.image_size}x{ds.env_config.image_size}); "
              f"source_obs {m.get('source_obs_dim')}; actions {m.get('action_names')}")
        print(f"  source {m['source']['path']} ({m['source']['task']}, sha256 {m['source']['sha256'][:12]})")
        print(f"  collected in {m.get('collect_seconds', float('nan')):.1f} s at code {m.get('code_revision')}")
        print(f"  env config {m['env_config']}")
    elif args.action == "validate":
        for line in ds.validate():
            print(f"  {line}")
        print(f"{ds.root}: valid ({len(ds.episodes)} episodes, {len(ds)} steps)")
    else:
        if not args.out:
            raise ConfigError("dataset export needs an output path: dronekt dataset export DIR OUT.npz")
        for key, (shape, dtype) in export_npz(ds, args.out).items():
            print(f"  {key}: {shape} {dtype}")
        print(f"wrote {args.out}")


def _pretrain(args: argparse.Namespace) -> None:
    from dronekt.pipeline.config import env_config
    from dronekt.pipeline.pretrain import pretrain

    out = args.out or f"runs/pretrain/{args.sensor}-{args.arch}-s{args.seed}"
    settings = PretrainConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(PretrainConfig)})
    s = pretrain(args.dataset, args.sensor, out, settings, seed=args.seed,
                 env_cfg=env_config(args.config) if args.config else None, frame_stack=args.frame_stack,
                 init=args.init, round0=args.round0, workers=args.workers,
                 progress=not args.no_progress and sys.stderr.isatty(), overwrite=args.overwrite)
    for r in s["rounds"][1:]:
        print(f"round {r['round']}: flew {r['episodes']} episodes ({r['steps']} steps, success "
              f"{r['flight_success_rate']:.0%}), {r['epochs']} epochs, val policy loss {r['val_policy_loss']:.4f}")
    rate = f", pre-trained success rate {s['success_rate']:.1%}" if "success_rate" in s else ""
    print(f"{args.sensor}/{args.arch}: {s['epochs']} epochs in {s['wall_seconds']:.0f} s, val policy loss "
          f"{s['val_policy_loss']:.4f}, value loss {s['val_value_loss']:.4f}{rate} -> {out}")


def _finetune(args: argparse.Namespace) -> None:
    from dronekt.pipeline.config import FINETUNE_OVERRIDES, ppo_config
    from dronekt.pipeline.finetune import finetune

    overrides = {**FINETUNE_OVERRIDES, "max_steps": args.max_steps, "n_envs": args.workers}
    ppo = dataclasses.replace(ppo_config(args.config, **overrides), **_ppo_overrides(args.ppo))
    out = args.out or f"runs/finetune/{Path(args.pretrained).name}"
    s = finetune(args.pretrained, args.seed, out, ppo, sensor=args.sensor,
                 progress_bar=not args.no_progress and sys.stdout.isatty(), device=args.device,
                 overwrite=args.overwrite, critic_warmup=args.critic_warmup,
                 distill=args.distill, distill_iterations=args.distill_iterations, anneal=args.anneal,
                 resume=args.resume).summary
    print(f"{s['task']}: {'converged' if s['converged'] else 'NOT converged'}; "
          f"phase 1 {s['collect_seconds']:.0f} s ({s['dataset_steps']} steps), phase 2 {s['pretrain_seconds']:.0f} s "
          f"({s['pretrain_epochs']} epochs), phase 3 {s['finetune_seconds']:.0f} s ({s['finetune_timesteps']} steps); "
          f"total {s['total_seconds']:.0f} s, {s['total_timesteps']} env steps -> {out}")


def _viz(args: argparse.Namespace) -> None:
    if args.what == "curves":
        from dronekt.viz.curves import plot_curves

        if not args.inputs:
            raise ConfigError("viz curves takes one or more run folders of train or finetune")
        plot_curves(args.inputs, args.out, title=args.title)
        print(f"wrote {args.out} ({len(args.inputs)} runs)")
        return
    if args.what == "world":
        from dronekt.viz.world_figure import world_figure

        world_figure(args.out, config=args.inputs[0] if args.inputs else "default")
        print(f"wrote {args.out}")
        return
    from dronekt.viz.rerun_viz import record_episodes, record_rollouts

    if len(args.inputs) != 1:
        raise ConfigError(f"viz {args.what} takes one dataset or checkpoint, got {len(args.inputs)}")
    if args.what == "episode":
        result = record_episodes(args.inputs[0], args.episode, args.out, recording_id=args.recording_id)
    else:
        result = record_rollouts(args.inputs[0], args.episodes, args.out, deterministic=args.deterministic,
                                 recording_id=args.recording_id)
    print(f"wrote {result['file']}: episodes {result['episodes']}, {result['steps']} steps, "
          f"{result['bytes'] / 1e6:.1f} MB; open it with `rerun {result['file']}`")


def _rerun(args: argparse.Namespace) -> None:
    from dronekt.pipeline.rerun import rerun

    s = rerun(args.run, args.out, overwrite=args.overwrite, progress=not args.no_progress and sys.stdout.isatty())
    if "counts" in s:  # a dataset's manifest
        print(f"collected {args.run} again: {s['counts']['episodes']} episodes, {s['counts']['steps']} steps, "
              f"{s['collect_seconds']:.0f} s -> {args.out}")
        return
    steps = s.get("total_timesteps", s.get("timesteps", s.get("samples")))
    print(f"reran {args.run} ({s.get('phase', 'train')}, {s['task']}): {steps} steps, "
          f"{s['wall_seconds']:.0f} s -> {args.out}")


def _benchmark(args: argparse.Namespace) -> None:
    if args.action == "run":
        from dronekt.pipeline.benchmark import run_grid

        run_grid(args.seeds, tuple(args.tasks), runs=args.runs, results=args.results, config=args.config,
                 max_steps=args.max_steps, episodes=args.episodes, workers=args.workers,
                 methods=tuple(args.methods), ray=args.ray, log=lambda line: print(line, flush=True))
    elif args.action == "status":
        from dronekt.pipeline.benchmark import grid_status

        print("\n".join(grid_status(args.seeds, tuple(args.tasks), tuple(args.methods), args.runs, args.results)))
    else:
        from dronekt.viz.report import build_report

        path = build_report(args.results, args.out)
        print(f"wrote {path}")


OVERWRITE_HELP = "replace the run already in --out (its folder is cleared first); without it, it is refused"
RESUME_HELP = ("continue the killed run in --out from its last checkpoint (the same command again, "
               "with --resume); a run without one starts over")
DEVICE_HELP = "auto (a CUDA GPU for the CNNs where there is one, else the CPU), cpu or cuda[:N]"


def _train_parser(sub) -> None:
    from dronekt.pipeline.policies import ARCHS

    t = sub.add_parser("train", help="PPO from scratch until the stopping rule (source agent or baseline)")
    t.add_argument("--task", required=True, choices=list(TASKS))
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--out", help="run folder (default runs/source|baseline/TASK-CONFIG-sSEED)")
    t.add_argument("--config", default="default", help=f"env and PPO preset: {', '.join(PRESETS)}")
    t.add_argument("--max-steps", type=int, help="step budget; a run that hits it is not converged")
    t.add_argument("--workers", type=int, help="envs in subprocesses (default: the preset's)")
    t.add_argument("--arch", choices=["mlp", *ARCHS], help="network (navigation: mlp; search: nature_cnn)")
    t.add_argument("--set", nargs="+", default=[], metavar="FIELD=VALUE",
                   help="change the world's EnvConfig fields (calibration), e.g. --set room_size=8 n_pillars=4")
    t.add_argument("--ppo", nargs="+", default=[], metavar="FIELD=VALUE",
                   help="change PPOConfig fields, e.g. --ppo learning_rate=1e-4 (baselines keep the defaults)")
    t.add_argument("--device", default="auto", help=DEVICE_HELP)
    t.add_argument("--overwrite", action="store_true", help=OVERWRITE_HELP)
    t.add_argument("--resume", action="store_true", help=RESUME_HELP)
    t.add_argument("--checkpoint-every", type=int, default=1, metavar="N",
                   help="save checkpoint/ every N iterations, to --resume from (0: never)")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    t.set_defaults(func=_train)


def _evaluate_parser(sub) -> None:
    e = sub.add_parser("evaluate", help="success rate and mean return on fresh worlds")
    e.add_argument("checkpoint", help="a run folder or a model.zip")
    e.add_argument("--episodes", type=int, default=100)
    e.add_argument("--deterministic", action="store_true", help="argmax actions instead of sampling")
    e.add_argument("--temperature", type=float, default=1.0,
                   help="sample from softmax(logits / T): below 1 sharper (--deterministic is the limit 0)")
    e.add_argument("--task", choices=list(TASKS), help="refuse a checkpoint of another task")
    e.add_argument("--json", action="store_true", help="one JSON line")
    e.add_argument("--log", metavar="DIR", help="also write the flights as a dataset (same format as collect)")
    e.add_argument("--device", default="auto", help=DEVICE_HELP)
    e.set_defaults(func=_evaluate)


def _collect_parser(sub) -> None:
    c = sub.add_parser("collect", help="Phase 1: the source agent flies, every step is logged to MCAP")
    c.add_argument("--source", required=True, help="the source run folder or model.zip")
    c.add_argument("--episodes", type=int, default=300)
    c.add_argument("--workers", type=int, default=WORKERS)
    c.add_argument("--out", required=True, help="dataset folder")
    c.add_argument("--seed", type=int, default=0, help="selects the block of collection world seeds")
    c.add_argument("--resume", action="store_true", help="finish an interrupted collection")
    c.add_argument("--ray", nargs="?", const="local", metavar="ADDRESS",
                   help="shards as Ray tasks, --workers at a time: alone, on a Ray instance started for this "
                        "command; with auto or HOST:PORT, on that running cluster (`ray start --head`)")
    c.add_argument("--config", help="env preset (default: the source run's env config)")
    c.add_argument("--actor", help="a target-task run that flies instead, the source only labelling (a DAgger round)")
    c.add_argument("--round", type=int, default=0, help="with --actor: the relabel round K (1-9), its own world seeds")
    c.add_argument("--no-progress", action="store_true")
    c.set_defaults(func=_collect)


def _pretrain_parser(sub) -> None:
    from dronekt.pipeline.policies import ARCHS

    d = PretrainConfig()  # the defaults, in one place
    pt = sub.add_parser("pretrain", help="Phase 2: supervised pre-training of the target agent")
    pt.add_argument("--dataset", required=True, nargs="+",
                    help="dataset folder(s) of one world: a collection and its relabel (DAgger) rounds train together")
    pt.add_argument("--sensor", required=True, choices=list(SENSORS))
    pt.add_argument("--arch", default=d.arch, choices=list(ARCHS))
    pt.add_argument("--seed", type=int, default=0)
    pt.add_argument("--out", help="run folder (default runs/pretrain/SENSOR-ARCH-sSEED)")
    pt.add_argument("--max-epochs", type=int, default=d.max_epochs)
    pt.add_argument("--patience", type=int, default=d.patience, help="early stopping on the validation loss")
    pt.add_argument("--min-delta", type=float, default=d.min_delta,
                    help=f"least fall of the validation loss that resets the patience (default {d.min_delta}; "
                         "0 is the paper's rule)")
    pt.add_argument("--lr", dest="learning_rate", type=float, default=d.learning_rate,
                    help=f"Adam learning rate, the schedule's peak (default {d.learning_rate}; the paper's alpha 5e-4)")
    pt.add_argument("--lr-schedule", default=d.lr_schedule, choices=list(LR_SCHEDULES),
                    help="cosine: warm-up, then annealing to 0 at --schedule-epochs; constant: the paper's")
    pt.add_argument("--warmup-epochs", type=int, default=d.warmup_epochs, help="cosine: epochs of linear warm-up")
    pt.add_argument("--schedule-epochs", type=int, default=d.schedule_epochs,
                    help="cosine: the epoch where the rate reaches 0 (early stopping still decides the end)")
    pt.add_argument("--accelerator", default=d.accelerator, choices=["auto", "cpu", "gpu", "cuda"],
                    help="Lightning's accelerator: auto takes a GPU where there is one")
    pt.add_argument("--batch-size", type=int, default=d.batch_size)
    pt.add_argument("--precision", default=d.precision, choices=["bf16-mixed", "32-true"],
                    help="bfloat16 autocast (2.4x faster on a CPU with AMX or AVX512-BF16) or float32")
    pt.add_argument("--temperature", type=float, default=d.temperature,
                    help="the saved policy samples from softmax(logits / T): below 1 sharper than the source")
    pt.add_argument("--frame-stack", type=int, help="frames per observation (default: the dataset's env config)")
    pt.add_argument("--eval-episodes", type=int, default=d.eval_episodes,
                    help="episodes for the success rate (Table 5)")
    pt.add_argument("--config", help="the target task's env preset; must match the dataset's")
    pt.add_argument("--init", help="start from this `dronekt pretrain` run's weights (default: a fresh network)")
    pt.add_argument("--rounds", type=int, default=d.rounds,
                    help="relabel rounds after the fit (DAgger): the agent flies, the source labels, the fit goes on")
    pt.add_argument("--round0", metavar="RUN",
                    help="take round 0 from this finished `dronekt pretrain` run (same dataset and seed) instead of "
                         "fitting it: the rounds (or, with none, --temperature) go on from its weights; "
                         "its seconds count")
    pt.add_argument("--round-episodes", type=int, default=d.round_episodes,
                    help="episodes the agent flies in each round")
    pt.add_argument("--round-epochs", type=int, default=d.round_epochs, help="each round's cosine schedule, in epochs")
    pt.add_argument("--gap-weight", type=float, default=d.gap_weight,
                    help="policy-loss weight of relabelled states whose frames never show the target")
    pt.add_argument("--workers", type=int, default=WORKERS, help="processes flying each round")
    pt.add_argument("--overwrite", action="store_true", help=OVERWRITE_HELP)
    pt.add_argument("--no-progress", action="store_true")
    pt.set_defaults(func=_pretrain)


def _finetune_parser(sub) -> None:
    f = sub.add_parser("finetune", help="Phase 3: PPO from the pre-trained policy and value networks")
    f.add_argument("--pretrained", required=True, help="a `dronekt pretrain` run folder")
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--out", help="run folder (default runs/finetune/<pretrained run name>)")
    f.add_argument("--max-steps", type=int, help="step budget; a run that hits it is not converged")
    f.add_argument("--sensor", choices=list(SENSORS), help="refuse a run pre-trained for another sensor")
    f.add_argument("--config", default="default", choices=list(PRESETS), help="PPO preset")
    f.add_argument("--workers", type=int, help="envs in subprocesses")
    f.add_argument("--ppo", nargs="+", default=[], metavar="FIELD=VALUE",
                   help="change PPOConfig fields over FINETUNE_OVERRIDES, e.g. --ppo learning_rate=3e-4 target_kl=none")
    f.add_argument("--critic-warmup", type=int, default=0, metavar="N",
                   help="freeze the actor for the first N iterations while the critic learns (0: the paper's)")
    f.add_argument("--distill", type=float, default=0.0, metavar="W",
                   help="weight of the KL to the source's actions inside PPO's loss at the first update "
                        "(0: the paper's)")
    f.add_argument("--distill-iterations", type=int, default=10, metavar="N",
                   help="updates over which the distillation weight falls linearly to 0")
    f.add_argument("--anneal", type=int, default=0, metavar="N",
                   help="take a policy pre-trained at --temperature T < 1 back to temperature 1 over the first N "
                        "iterations (0: it stays sharpened, the paper's)")
    f.add_argument("--device", default="auto", help=DEVICE_HELP)
    f.add_argument("--overwrite", action="store_true", help=OVERWRITE_HELP)
    f.add_argument("--resume", action="store_true", help=RESUME_HELP)
    f.add_argument("--no-progress", action="store_true")
    f.set_defaults(func=_finetune)


def _dataset_parser(sub) -> None:
    d = sub.add_parser("dataset", help="inspect, check or export a dataset")
    d.add_argument("action", choices=["info", "validate", "export"])
    d.add_argument("path", help="dataset folder")
    d.add_argument("out", nargs="?", help="export: the .npz to write")
    d.set_defaults(func=_dataset)


def _viz_parser(sub) -> None:
    v = sub.add_parser("viz", help="Rerun recordings (.rrd) and training curves (.png), headless")
    v.add_argument("what", choices=["episode", "rollout", "curves", "world"])
    v.add_argument("inputs", nargs="*", help="episode: a dataset; rollout: a run or model.zip; curves: run folders; "
                                             "world: an env preset (default: default)")
    v.add_argument("--episode", type=int, nargs="+", default=[0], help="episode: dataset episode indices")
    v.add_argument("--episodes", type=int, default=3, help="rollout: episodes to fly (one recording, in sequence)")
    v.add_argument("--deterministic", action="store_true")
    v.add_argument("--title", default="", help="curves: figure title")
    v.add_argument("--recording-id", help="episode, rollout: the Rerun recording id (default: a new UUID per file; "
                                          "the same id merges files opened together)")
    v.add_argument("--out", required=True, help="the .rrd or .png to write")
    v.set_defaults(func=_viz)


def _rerun_parser(sub) -> None:
    rr = sub.add_parser("rerun", help="a train, pretrain or finetune run again, with the settings of its config.json; "
                                      "a dataset's collection again, from its manifest")
    rr.add_argument("run", help="the run folder (or dataset folder) to repeat")
    rr.add_argument("--out", required=True, help="the new run folder")
    rr.add_argument("--overwrite", action="store_true", help=OVERWRITE_HELP)
    rr.add_argument("--no-progress", action="store_true")
    rr.set_defaults(func=_rerun)


def _benchmark_parser(sub) -> None:
    from dronekt.pipeline.benchmark import BASELINE_TASKS, METHODS, PAPER_METHODS

    bm = sub.add_parser("benchmark", help="the paper's experiment grid (resumable) and its report")
    bm.add_argument("action", choices=["run", "status", "report"],
                    help="run the grid's missing runs; status: how far each run got; report: reports/REPORT.md")
    bm.add_argument("--seeds", type=int, default=3)
    bm.add_argument("--tasks", nargs="+", default=list(BASELINE_TASKS), choices=list(BASELINE_TASKS))
    bm.add_argument("--methods", nargs="+", default=list(PAPER_METHODS), choices=list(METHODS),
                    help="run only this part of the grid (baselines do not depend on the transfer method)")
    bm.add_argument("--config", default="default", help=f"the world and its PPO settings: {', '.join(PRESETS)}")
    bm.add_argument("--max-steps", type=int, help="step budget per PPO run (default: the preset's)")
    bm.add_argument("--episodes", type=int, default=300, help="Phase 1 episodes per dataset")
    bm.add_argument("--workers", type=int, default=WORKERS, help="Phase 1 workers")
    bm.add_argument("--runs", default="runs/benchmark", help="where run folders go (not committed)")
    bm.add_argument("--results", default="reports/results", help="one JSON per finished run (committed)")
    bm.add_argument("--ray", nargs="?", const="local", metavar="ADDRESS",
                    help="each run as a Ray task, as many at once as the CPUs allow: alone, on a Ray instance "
                         "started for this command; with auto or HOST:PORT, on that cluster (--runs on storage "
                         "every node mounts)")
    bm.add_argument("--out", default="reports/REPORT.md", help="report: the Markdown file to write")
    bm.set_defaults(func=_benchmark)


def _bench_parser(sub) -> None:
    b = sub.add_parser("bench", help="print speed figures")
    b.add_argument("what", choices=["env", "collect", "pretrain", "ppo", "viz"])
    b.add_argument("--source", help="collect: the source run (default: make source's)")
    b.add_argument("--dataset", help="pretrain, viz: the dataset (default: make collect's)")
    b.add_argument("--episodes", type=int, default=20, help="collect: episodes per measurement")
    b.add_argument("--ray", nargs="?", const="local", metavar="ADDRESS",
                   help="collect: the same episodes as Ray tasks too (local instance, or a cluster's address)")
    b.add_argument("--task", default="search-rgb", help="ppo: the task whose update is timed")
    b.add_argument("--config", default="default", help="env config preset")
    b.add_argument("--steps", type=int, default=2000)
    b.add_argument("--json", action="store_true", help="print one JSON object")
    b.set_defaults(func=_bench)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dronekt", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    for add in (_train_parser, _evaluate_parser, _collect_parser, _pretrain_parser, _finetune_parser,
                _dataset_parser, _viz_parser, _rerun_parser, _benchmark_parser, _bench_parser):
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except (DronektError, FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError) as err:
        # bad input (a setting, a file, a folder that cannot be written): one clear line; anything
        # else is a bug and shows its traceback
        print(f"dronekt {args.command}: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
