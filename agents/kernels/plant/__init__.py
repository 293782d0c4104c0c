"""The plant's kernels: the two-tank model (:mod:`.model`), the simulated sensors
(:mod:`.sensors`), the plant-side pump safety (:mod:`.safety`) and the controller's presence
(:mod:`.presence`)."""
