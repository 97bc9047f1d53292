"""The recorder process: every process's telemetry over UDP into one MCAP per run, live to Rerun."""
