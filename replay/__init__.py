"""The offline side: reading logs, and (to come) playback, verification, what-if runs and the rerun view."""
