"""The recorder's live gRPC stream, watched the way a remote machine would: ``rerun URL --save``
(the Rerun viewer's own client, without a window) connected while ``twotank run`` is running (the
realtime run of tests/nominal_realtime.py: its viewer connects once the stream listens, mid-run)."""

from __future__ import annotations

import numpy as np

from agents.shells.recorder.rrd import read_series
from agents.loop.simulate import load_trace
from nominal_realtime import nominal_run


def test_a_remote_viewer_connected_mid_run_receives_every_sample(tmp_path_factory):
    r = nominal_run(tmp_path_factory)
    assert r.rc == 0, r.log
    got = read_series(r.live, "/nominal/levels/h1")
    trace = load_trace(r.out / "nominal.npz")
    n = len(trace["h1_cm"])  # 81 samples: 0..80
    # Everything, including what was logged before the viewer connected (the server keeps it).
    assert list(got["seq"]) == list(range(n))
    assert np.array_equal(got["value"], np.asarray(trace["h1_cm"]))
    assert {"t", "seq", "wall_time"} <= got["timelines"]
