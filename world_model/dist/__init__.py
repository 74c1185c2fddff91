"""world_model.dist — everything that runs on Ray, the one place the project imports it.

``cluster`` (start a local instance or join one, bounded in time), ``sweep_tasks`` (a sweep's runs as Ray
tasks, retried on worker death), ``collection`` (episodes collected on actors, published by index) and
``sharded`` (a population ``[N, dim θ]`` evaluated over actors, each building its own evaluator). One
machine never needs it: ``--workers 1`` does not import this package.
"""
