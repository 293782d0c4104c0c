"""What a run leaves, read back: the report (:mod:`.report`), ``twotank export`` (:mod:`.export`,
:mod:`.traces`), ``twotank replay`` (:mod:`.replay`) and ``twotank view`` (:mod:`.view`)."""
