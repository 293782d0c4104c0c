"""twotank-lab: the lab in its layers, from the ground up — core, kernels, loop, bus, shells,
hardware, apps (docs/layout.md says what each module holds)."""
