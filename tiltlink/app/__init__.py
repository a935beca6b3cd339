"""The applications: run, replay, calibrate, watch, sensors and the command line. Wiring only."""

__all__: list[str] = []
