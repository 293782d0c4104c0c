"""The real rig: serial protocol (:mod:`.protocol`) and calibration (:mod:`.calibration`) kernels,
the Arduino emulator on a pseudo-terminal (:mod:`.emulator`), the compiled firmware in an AVR
simulator closed over the plant (:mod:`.boardsim`), the rig-bridge agent (:mod:`.agent`) and
``twotank calibrate`` (:mod:`.calibrate`)."""
