"""The silhouette proxy: which splats it keeps, that it keeps the silhouette, and that a Deformer iterating on
it still deforms and scores every splat."""

from __future__ import annotations

import numpy as np
import pytest

from warpcage import CageRig, Camera, Deformer, build_cage, silhouette_iou, splats_from_mesh
from warpcage.demo import bend_about_axis
from warpcage.errors import WarpcageError
from warpcage.mesh_splats import demo_mesh
from warpcage.proxy import SilhouetteProxy, silhouette_proxy


@pytest.fixture(scope="module")
def scene():
    """3000 splats on the bundled ant, its cage, a side view and the silhouette of a bent head."""
    v, f, c = demo_mesh()
    splats = splats_from_mesh(v, f, n=3000, colors=c, seed=1)
    cage = build_cage(splats, target_faces=300)
    camera = Camera.framing(cage.vertices, (0.0, 1.0, 0.0), 64, 64, 40.0, elevation_degrees=0.0, fill=0.9)
    rig = CageRig(splats, cage, outside="rigid", device="cpu")
    lo, hi = splats.bounds()
    length = hi[2] - lo[2]
    bent = bend_about_axis(
        cage.vertices,
        pivot=np.array([0.0, 0.5 * (lo[1] + hi[1]), lo[2] + 0.62 * length]),
        axis=np.array([1.0, 0.0, 0.0]),
        along=np.array([0.0, 0.0, 1.0]),
        start=0.0,
        end=0.25 * length,
        angle_degrees=30.0,
    )
    target = np.clip(rig.render(camera, rig.deform_on_device(bent)[0]).alpha.numpy(), 0.0, 1.0).copy()
    return rig, camera, target


def test_proxy_keeps_the_silhouette_with_fewer_splats(scene):
    rig, camera, _ = scene
    proxy = silhouette_proxy(rig, camera, min_iou=0.97, min_splats=300)
    assert proxy is not None and proxy.parent is rig and proxy.camera is camera
    assert 300 <= proxy.num_splats <= len(rig.rest) // 2
    assert np.all(np.diff(proxy.index) > 0) and proxy.index[-1] < len(rig.rest)
    assert proxy.rest_iou >= 0.97
    # the rest silhouette of the proxy rig, rendered anew, is the one that was measured
    full = rig.render(camera).alpha.numpy() > 0.5
    mine = proxy.rig.render(camera, alpha_only=True).alpha.numpy()
    assert silhouette_iou(mine, full.astype(np.float32)) == pytest.approx(proxy.rest_iou, abs=5e-3)
    # the kept splats, inflated by one common factor; the rig shares the parent's Poisson factorisation
    kept = rig.bound_splats.subset(proxy.index)
    np.testing.assert_allclose(proxy.rig.splats.means, kept.means)
    np.testing.assert_allclose(proxy.rig.splats.log_scales - kept.log_scales, np.log(proxy.inflation), atol=1e-6)
    assert proxy.rig.poisson is rig.poisson
    assert proxy.rig.cage is rig.cage


def test_proxy_prefers_visible_splats(scene):
    """Splats hidden behind others or off-screen contribute nothing to the view and are never kept."""
    rig, camera, _ = scene
    proxy = silhouette_proxy(rig, camera, min_iou=0.9, min_splats=300)
    assert proxy is not None
    from warpcage.rendering import Rasterizer

    rasterizer = Rasterizer()
    rig.render(camera, rasterizer=rasterizer)
    weights = rasterizer.blending_weights().numpy()
    assert np.all(weights[proxy.index] > 0.0)


def test_no_proxy_when_it_would_not_be_smaller(scene):
    rig, camera, _ = scene
    assert silhouette_proxy(rig, camera, min_splats=len(rig.rest)) is None  # more than half the rig
    assert silhouette_proxy(rig, camera, min_iou=1.0, min_splats=300, max_splats=400) is None  # unreachable
    with pytest.raises(WarpcageError, match="min_iou"):
        silhouette_proxy(rig, camera, min_iou=0.0)


def test_deformer_on_a_proxy_deforms_and_scores_every_splat(scene):
    rig, camera, target = scene
    proxy = silhouette_proxy(rig, camera, min_iou=0.97, min_splats=300)
    assert proxy is not None
    deformer = Deformer(rig, camera, target, proxy=proxy)
    assert deformer.loop_rig is proxy.rig and deformer._step_means.shape == (proxy.num_splats,)
    result = deformer.run(40, progress=False, patience=0)
    m = result.metrics
    assert m["proxy_splats"] == proxy.num_splats and m["proxy_rest_iou"] == proxy.rest_iou
    assert len(result.splats) == len(rig.rest) and m["n_gaussians_deformed"] == len(rig.rest)
    # the reported IoU is that of all splats under the final cage, not the proxy's
    all_splats = rig.render(camera, rig.deform(result.cage_vertices)[2], alpha_only=True).alpha.numpy()
    assert m["iou_after"] == pytest.approx(silhouette_iou(all_splats, target), abs=1e-9)
    assert m["iou_after"] > m["iou_before"] + 0.02
    # the same iterations on all splats end close by
    full = Deformer(rig, camera, target, proxy=False)
    assert full.proxy is None and full.loop_rig is rig
    full_result = full.run(40, progress=False, patience=0)
    assert full_result.metrics["proxy_splats"] == 0
    assert abs(full_result.metrics["iou_after"] - m["iou_after"]) < 0.03


def test_proxy_choice_and_its_checks(scene):
    rig, camera, target = scene
    assert Deformer(rig, camera, target).proxy is None  # automatic on the CPU, but 3000 splats are too few
    other = Camera.framing(rig.rest_vertices, (0.0, 1.0, 0.0), 64, 64, 40.0, elevation_degrees=0.0, fill=0.9)
    proxy = silhouette_proxy(rig, camera, min_iou=0.9, min_splats=300)
    assert isinstance(proxy, SilhouetteProxy)
    with pytest.raises(WarpcageError, match="another rig or camera"):
        Deformer(rig, other, target, proxy=proxy)


def test_automatic_proxy_only_for_the_sketch_view_alone(scene, monkeypatch):
    """A guidance term renders other views, which a proxy of the sketch view does not keep: no automatic proxy."""
    import warpcage.optimize as optimize

    rig, camera, target = scene
    calls = []
    monkeypatch.setattr(optimize, "silhouette_proxy", lambda *a, **k: calls.append(a) or None)

    class NoTerm:
        capturable = True

        def add_to(self, loss, splats, rig):
            pass

    Deformer(rig, camera, target)
    assert len(calls) == 1  # on the CPU the automatic choice looks for one
    Deformer(rig, camera, target, loss_terms=[NoTerm()])
    Deformer(rig, camera, target, proxy=False)
    assert len(calls) == 1
    Deformer(rig, camera, target, loss_terms=[NoTerm()], proxy=True)
    assert len(calls) == 2
