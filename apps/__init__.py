"""The command lines a user runs: train, play, export, experiment, report, view; benches and probes in apps.bench
and apps.probe."""
