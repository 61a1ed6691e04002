"""Row-parallel CPU launches (warpcage.parallel): the same results bit for bit as one launch, and the thread
count's one setting."""

from __future__ import annotations

import numpy as np
import pytest
from ref_cage import interior_points, make_cage

from warpcage.coordinates import CageMap, cage_coordinates, classify_points
from warpcage.errors import WarpcageError
from warpcage.parallel import MAX_CPU_THREADS, MIN_ROWS_PER_THREAD, cpu_threads


def test_cpu_threads_reads_the_environment(monkeypatch):
    monkeypatch.delenv("WARPCAGE_CPU_THREADS", raising=False)
    assert 1 <= cpu_threads() <= MAX_CPU_THREADS
    monkeypatch.setenv("WARPCAGE_CPU_THREADS", "3")
    assert cpu_threads() == 3
    for bad in ("0", "-2", "two", "1.5", str(MAX_CPU_THREADS + 1)):
        monkeypatch.setenv("WARPCAGE_CPU_THREADS", bad)
        with pytest.raises(WarpcageError, match="WARPCAGE_CPU_THREADS"):
            cpu_threads()


@pytest.mark.parametrize("kind", ["green", "mvc"])
def test_split_launches_equal_one_launch(monkeypatch, rng, kind):
    """Classification, the dense tables, and the dense (float32 and float16) and recomputed maps, on 3 host
    threads (rows cut into 3 uneven slices; the float16 map's threads have two rows each, the last one) against 1:
    equal bit for bit."""
    cage = make_cage("bump")
    count = 6 * MIN_ROWS_PER_THREAD + 7
    x = interior_points("bump", count, rng)
    deformed = cage.vertices * np.array([1.2, 0.9, 1.0]) + 0.05 * rng.normal(size=cage.vertices.shape)
    results = {}
    for threads in ("1", "3"):
        monkeypatch.setenv("WARPCAGE_CPU_THREADS", threads)
        winding, distance, nearest = classify_points(x, cage.vertices, cage.faces, device="cpu")
        tables = cage_coordinates(x, cage.vertices, cage.faces, kind=kind, device="cpu").numpy()
        maps = []
        for mode in ("dense", "recompute"):
            cage_map = CageMap(x, cage, kind=kind, coordinates=mode, device="cpu")
            maps += [a.numpy() for a in cage_map.apply(deformed)]
            if mode == "dense":  # and the packed float16 copies
                maps += [a.numpy() for a in cage_map.apply(deformed, tables="float16")]
        results[threads] = [winding, distance, nearest, tables.phi, tables.psi, tables.grad_phi, tables.grad_psi, *maps]
    for one, split in zip(results["1"], results["3"]):
        assert one.shape == split.shape and np.array_equal(one, split)
    assert np.abs(results["3"][-1]).max() > 0.5  # the Jacobians are there, not zeros
