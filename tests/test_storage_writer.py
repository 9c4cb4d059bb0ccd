"""The dataset writer's commits: arrays grow geometrically in whole Zarr chunks, readers see the published rows."""

from __future__ import annotations

import numpy as np
import zarr

from seqampc import data, systems
from seqampc.data.storage import REJECTED_ARRAYS, SAMPLE_ARRAYS


def test_commits_grow_arrays_geometrically_and_readers_see_only_published_rows(get_design, tmp_path):
    s = systems.make("kinematic_vehicle")
    get_design("kinematic_vehicle")
    out = tmp_path / "ds"
    data.generate(s, 6, out, chunk_size=2, workers=1, progress=False)
    g = zarr.open_group(str(out), mode="r")
    n, r = int(g.attrs["n_samples"]), int(g.attrs["n_rejected"])
    assert n == 6
    for grp, names, count in ((g, SAMPLE_ARRAYS, n), (g["rejected"], REJECTED_ARRAYS, r)):
        for name in names:
            arr = grp[name]
            if count:
                assert arr.shape[0] >= count and arr.shape[0] % arr.chunks[0] == 0, (name, arr.shape, arr.chunks)
    ds = data.open_dataset(out)
    assert len(ds) == 6 and ds.x0[:].shape == (6, s.nx)
    assert bool(ds.verify().all())
    X = np.asarray(ds.X[:])
    # the stored rows are the expert's own rollouts from the stored x0 (nothing from beyond the published rows)
    np.testing.assert_allclose(X[:, 0], ds.x0[:], atol=1e-12)
    assert np.all(np.abs(X).sum(axis=(1, 2)) > 0)
    data.generate(s, 10, out, chunk_size=2, workers=1, progress=False)  # extend: writes past the first rows
    ds2 = data.open_dataset(out)
    assert len(ds2) == 10
    np.testing.assert_array_equal(np.asarray(ds2.X[:6]), X)
    assert bool(ds2.verify().all())
