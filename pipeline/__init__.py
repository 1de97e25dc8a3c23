"""The pipeline, by concern, each sub-package importing only from those below it (`make lint`):

    cli                    the command line
    api, experiments       the Python API; the benchmark grid, speed benchmarks, repeated runs
    phases                 PPO, Phase 2 (data module, fit, relabel rounds), Phase 3
    data                   MCAP datasets, Phase 1's collection, Phase 2's decoded cache
    agents                 networks and checkpoints
    sim                    quadrotor, world, views, env
    cluster                Ray jobs
    runinfo, methods       run folders, cards and machine records; the grid's methods, Phase 3's aids
    config, checks, errors settings, their checks and the errors a user sees

Nothing here is imported with the package: `dronekt.pipeline.config` loads neither pybullet nor torch."""
