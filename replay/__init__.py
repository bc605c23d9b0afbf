"""The offline side: reading logs, playback onto the bus, deterministic re-run and verification, what-if
re-runs, the rerun view and the episode catalog (DESIGN.md §5). Imports capture, twin, planning and learn;
never the CLI."""
