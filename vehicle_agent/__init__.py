"""The onboard program: model, equilibria, controller, estimators, CAN I/O, safety, telemetry."""
