"""System identification: from a rig's recordings to its model file (``twotank identify``).

kernel.py: the model with the fitted parameters (the plant kernel, open loop; numpy only);
recording.py: run directories and .mcap archives → (t, h1, h2, u); fit.py: least squares on the
simulation error with intervals (scipy, the ``identify`` extra); report.py: CSV + PNG; cli.py.
"""
