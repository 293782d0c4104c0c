"""The real rig: the serial protocol (:mod:`.protocol`), the link (:mod:`.link`), the sensor
calibration (:mod:`.calibration`), the rig's config (:mod:`.config`), the rig-bridge agent
(:mod:`.rig`: the plant-side shell over the serial board, :mod:`.bridge`), the Arduino emulator on a pseudo-terminal (:mod:`.emulator`) and the
compiled firmware in an AVR simulator closed over the plant (:mod:`.boardsim`)."""
