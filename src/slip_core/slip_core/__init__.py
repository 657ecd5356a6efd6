"""slip_core: the pure-Python heart of slip-stack (never imports rclpy).

Layers, each importing only from those below it (checked by import-linter, see pyproject.toml):

    cli        the ``slip`` command line
    reports    evaluation, benchmarks, run reports, plots (matplotlib)
    io         MCAP bags, process launching
    learning   datasets, estimators, the trainer, law tabulation (scikit-learn, scipy.stats)
    sweeps     the parallel engine on Dask, Zarr result stores, basins, deadbeat domains, progress bars (tqdm)
    runtime    simulator loop, solve runner, monitoring, topics (logic with a clock, no ROS)
    control    Command and Controller, one algorithm per module, the factory
    artifacts  model files, the manifest and its checked load, model bundles (models as bytes)
    physics    parameters, failure codes, the step map, gaits
    numerics   finite differences, Newton with continuation
"""

__version__ = "0.1.0"
