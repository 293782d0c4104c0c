"""The plant: the two-tank model kernel (:mod:`.model`) and the sim-plant agent."""
