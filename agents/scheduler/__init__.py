"""The scheduler: the scenario's reference trajectory and disturbance events over time."""
