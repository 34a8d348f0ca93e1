"""The moebius regime's registered alternative: trimmed ICP with the trim chosen by a symmetric
trimmed distance, on a synthetic movie with ground truth."""

from __future__ import annotations

import warnings

import numpy as np

from tissuecarto import regimes
from tissuecarto.geometry import SurfaceLocator
from tissuecarto.registration import register
from tissuecarto.synthetic import keyframe_uv, synthetic_movie


def test_trimmed_registration_escapes_the_wrong_local_minimum():
    # frame 7 of the 'large' egg movie: ICP trimmed at 0.3 from the inertia alignment ends
    # turned about the long axis (median material error ~2 µm); the score picks a trim that
    # does not
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mv = synthetic_movie(shape="egg", deformation="large", n_frames=10, n_vertices=3000,
                             render=False, seed=0)
    key = keyframe_uv(mv, 0)
    target = mv.meshes[7]
    truth = mv.positions(mv.material_points(key.vertices, 0), 7)

    def median_error(T):
        return float(np.median(np.linalg.norm(key.transform(T).vertices - truth, axis=1)))

    T03, _ = register(key, target, scale=True, shear=True, prealign=True,
                      point_to_plane=False, trim=0.3)
    T, trim = regimes.trimmed_registration(key, target, True, True)
    assert trim in regimes.PREALIGN_TRIMS
    assert median_error(T03) > 1.0
    assert median_error(T) < 0.5
    loc = SurfaceLocator(target.vertices, target.faces)
    assert regimes.trimmed_score(key.transform(T), target, loc) \
        <= regimes.trimmed_score(key.transform(T03), target, loc)
