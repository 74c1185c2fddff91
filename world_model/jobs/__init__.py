"""world_model.jobs — every entry point as an importable job: ``parse_args(argv)`` and ``main(argv)``.

``scripts/NAME.py`` runs ``world_model.jobs.NAME.main`` under ``cli.run_main`` (one-line errors, exit
codes), so another program — a sweep, a test — can parse a job's flags and run it in process. Jobs:
collect_data, train_model, run_mpc, train_agent (the online loop), policy_search, race, bench_planner,
summarize, view_run, sweep (a grid of one job's runs, here or on Ray).
"""
