"""The pipeline, by concern, each sub-package importing only from those below it (`make lint`):

    cli                    the command line
    api, experiments       the Python API; the benchmark grid, speed benchmarks, repeated runs
    phases                 PPO, Phase 2 (data module, fit, relabel rounds), Phase 3
    data                   MCAP datasets and Phase 1's collection
    agents                 networks and checkpoints
    sim                    quadrotor, world, views, env
    cluster, runinfo       Ray jobs; run folders, cards and machine records
    config, errors         settings and the errors a user sees

Nothing here is imported with the package: `dronekt.pipeline.config` loads neither pybullet nor torch."""
