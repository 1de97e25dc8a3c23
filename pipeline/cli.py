"""The `dronekt` command: one subcommand per phase, plus datasets, visualisation and benchmarks."""

from __future__ import annotations

import argparse
import sys


def _bench(args: argparse.Namespace) -> None:
    from pipeline import bench

    if args.what == "env":
        bench.print_table(bench.bench_env(args.config, args.steps), args.json)


def _train(args: argparse.Namespace) -> None:
    from pipeline.config import env_config, ppo_config
    from pipeline.train import train

    ppo = ppo_config(args.config, max_steps=args.max_steps, n_envs=args.workers)
    out = args.out or f"runs/{'source' if args.task == 'navigation' else 'baseline'}/{args.task}-{args.config}-s{args.seed}"
    result = train(args.task, args.seed, out, env_config(args.config), ppo, arch=args.arch,
                   progress_bar=not args.no_progress and sys.stdout.isatty())
    s = result.summary
    print(f"{args.task} seed {args.seed}: {'converged' if s['converged'] else 'NOT converged'} after "
          f"{s['timesteps']} steps, {s['iterations']} iterations, {s['wall_seconds']:.0f} s -> {result.run_dir}")


def _evaluate(args: argparse.Namespace) -> None:
    import json

    from pipeline.train import evaluate, load_agent

    model, meta = load_agent(args.checkpoint, args.task)
    result = evaluate(model, meta, args.episodes, args.deterministic)
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{meta['task']}: success rate {result['success_rate']:.1%} over {args.episodes} episodes, "
              f"mean return {result['mean_return']:.2f}, mean length {result['mean_length']:.1f}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dronekt", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    from pipeline.env import TASKS
    from pipeline.policies import ARCHS

    t = sub.add_parser("train", help="PPO from scratch until the stopping rule (source agent or baseline)")
    t.add_argument("--task", required=True, choices=list(TASKS))
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--out", help="run folder (default runs/source|baseline/TASK-CONFIG-sSEED)")
    t.add_argument("--config", default="default", help="env and PPO preset: default or tiny")
    t.add_argument("--max-steps", type=int, help="step budget; a run that hits it is not converged")
    t.add_argument("--workers", type=int, help="envs in subprocesses (default: the preset's)")
    t.add_argument("--arch", choices=["mlp", *ARCHS], help="network (navigation: mlp; search: nature_cnn)")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    t.set_defaults(func=_train)

    e = sub.add_parser("evaluate", help="success rate and mean return on fresh worlds")
    e.add_argument("checkpoint", help="a run folder or a model.zip")
    e.add_argument("--episodes", type=int, default=100)
    e.add_argument("--deterministic", action="store_true", help="argmax actions instead of sampling")
    e.add_argument("--task", choices=list(TASKS), help="refuse a checkpoint of another task")
    e.add_argument("--json", action="store_true", help="one JSON line")
    e.set_defaults(func=_evaluate)

    b = sub.add_parser("bench", help="print speed figures")
    b.add_argument("what", choices=["env"])
    b.add_argument("--config", default="default", help="env config preset")
    b.add_argument("--steps", type=int, default=2000)
    b.add_argument("--json", action="store_true", help="print one JSON object")
    b.set_defaults(func=_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except (ValueError, FileNotFoundError) as err:  # bad input: one clear line, no traceback
        print(f"dronekt {args.command}: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
