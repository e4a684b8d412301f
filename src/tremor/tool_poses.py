"""The instrument's poses refined on its markers' pixels in both cameras.

A triangulated point is far less certain in depth than across (the baseline
is short against the working distance); pixel residuals weigh each
direction by what the cameras actually see. Each marker is weighed by the
scatter of its own residuals over the session (a dot seen obliquely has a
blob centre several times less precise than one facing the camera), and
each observation by its marker's jitter over the frames around it (while it
is turned away). The pixels alone give every direction of a pose but the
roll about a pair's axis; the rotation, poorly given by dots nearly on one
line (a pair's tilt by two depths only), is solved for all frames together
with a penalty on the change of the turning rate (the instrument turns
smoothly; its tremor is in the position), so such a frame takes it from the
frames around, while the position stays each frame's own.

Gauss-Newton by hand rather than scipy.optimize.least_squares (too slow on
long videos): the normal equations are 6 x 6 blocks per frame, coupled only
through the turning-rate chain's band, and the diagonal blocks of their
inverse give each pose's covariance, which the trajectory carries to the
spectrum's noise floor.
"""
from __future__ import annotations

import numpy as np
from scipy import linalg, sparse
from scipy.sparse.linalg import spsolve
from scipy.spatial.transform import Rotation

from tremor.calibration import StereoRig


def project_pair(rig, xyz):
    """(k, 3) left-camera points, mm -> (k, 4) distorted pixels, left then right."""
    return np.hstack([rig.project(xyz, "left"), rig.project(xyz, "right")])


def _marker_whitening(residual, marker, n_markers, pixel_sigma_px, *, prior_count=10.0, chi2_reject=18.5):
    """Per marker (n_markers, 4, 4): maps a residual to pixel_sigma_px-equivalent pixels by that marker's scatter.

    A marker's scatter is the covariance of its residuals (left x, y, right
    x, y; the two cameras' errors of one blob are correlated, and only what
    differs between them is a depth error) over the session, about their
    mean (a constant offset is model error, not noise), shrunk towards
    ``pixel_sigma_px`` isotropic with the weight of ``prior_count``
    observations. Residuals beyond the ``chi2_reject`` contour (99.9 % for 4
    degrees of freedom) are left out, so that a wrong match does not inflate
    it.
    """
    whitening = np.tile(np.eye(4), (n_markers, 1, 1))
    prior = pixel_sigma_px ** 2 * np.eye(4)
    for j in range(n_markers):
        own = residual[marker == j]
        if len(own) == 0:
            continue
        keep = np.ones(len(own), dtype=bool)
        for _ in range(2):
            deviation = own - own[keep].mean(0)
            covariance = (deviation[keep].T @ deviation[keep] + prior_count * prior) / (keep.sum() + prior_count)
            keep = np.einsum("ki,ij,kj->k", deviation, np.linalg.inv(covariance), deviation) <= chi2_reject
        whitening[j] = pixel_sigma_px * np.linalg.inv(np.linalg.cholesky(covariance))
    return whitening


def _local_scale(residual, marker, frame_of, pixel_sigma_px, *, window=10, prior_count=4.0):
    """(k, 4) factor on each observation's pixel residual (left x, y, right x, y): pixel_sigma_px over its local jitter.

    A dot turning away from a camera becomes a thin sliver whose centre
    jitters several times more than when it faces it, for as long as it stays
    turned. Each marker's residuals are taken in time order; their second
    differences (blind to a slowly varying offset) give the jitter, averaged
    over ``window`` observations either side and shrunk towards
    ``pixel_sigma_px`` with the weight of ``prior_count`` observations.
    """
    scale = np.ones((len(marker), 4))
    for j in np.unique(marker):
        own = np.flatnonzero(marker == j)
        own = own[np.argsort(frame_of[own], kind="stable")]
        if len(own) < 3:
            continue
        r = residual[own]
        second = np.zeros_like(r)
        second[1:-1] = (r[2:] - 2 * r[1:-1] + r[:-2]) ** 2 / 6
        second[0], second[-1] = second[1], second[-2]
        position = np.arange(len(own))
        low, high = np.maximum(position - window, 0), np.minimum(position + window + 1, len(own))
        for column in (0, 2):
            summed = np.r_[0.0, np.cumsum(second[:, column] + second[:, column + 1])]
            total, count = summed[high] - summed[low], high - low
            variance = (total + prior_count * 2 * pixel_sigma_px ** 2) / (2 * count + 2 * prior_count)
            scale[own, column:column + 2] = (pixel_sigma_px / np.sqrt(variance))[:, None]
    return scale


def _turn_chain(frames, strength, max_step):
    """Second differences of the frames' rotations in time, as a sparse (3 m, 6 n) operator on their pose updates.

    ``frames`` (n,) are the posed frames' indices, increasing. Each triple of
    consecutive posed frames ``a < b < c``, no step longer than ``max_step``
    frames, gives one row block: the change of the turning rate,
    ``((r_c - r_b) / d2 - (r_b - r_a) / d1) / ((d1 + d2) / 2)``, times
    ``strength``; ``r`` are the rotation-vector parts (columns 0-2 of each
    frame's six) of left perturbations.

    Returns
    -------
    operator : (3 m, 6 n) scipy.sparse.csr_matrix
    triples : (m, 3) int ndarray
        Positions (into ``frames``) of each triple.
    weights : (m, 3) ndarray
        Each triple's coefficients (without the unit blocks).
    """
    step = np.diff(frames).astype(float)
    middle = np.flatnonzero((step[:-1] <= max_step) & (step[1:] <= max_step)) + 1
    triples = np.column_stack([middle - 1, middle, middle + 1]).astype(int)
    d1, d2 = step[middle - 1], step[middle]
    weights = strength * np.column_stack([1 / d1, -1 / d1 - 1 / d2, 1 / d2]) / ((d1 + d2) / 2)[:, None]
    rows = (3 * np.arange(len(triples))[:, None, None] + np.arange(3)[None, None, :]).repeat(3, axis=1)
    cols = 6 * triples[:, :, None] + np.arange(3)[None, None, :]
    values = np.broadcast_to(weights[:, :, None], rows.shape)
    operator = sparse.csr_matrix((values.ravel(), (rows.ravel(), cols.ravel())),
                                 shape=(3 * len(triples), 6 * len(frames)))
    return operator, triples, weights


def _turn_changes(rotation, triples, weights):
    """(m, 3) the rotations' weighted changes of turning rate (see :func:`_turn_chain`), exact, rad."""
    before = (rotation[triples[:, 1]] * rotation[triples[:, 0]].inv()).as_rotvec()
    after = (rotation[triples[:, 2]] * rotation[triples[:, 1]].inv()).as_rotvec()
    return weights[:, 2:3] * after - weights[:, 0:1] * before


def _inverse_diagonal_blocks(matrix, block):
    """Diagonal (block, block) blocks of the inverse of a banded symmetric positive-definite sparse matrix.

    scipy has no selected inversion: the banded Cholesky factor, then the
    Takahashi recursion over the band only (``O(n p^2)`` for half-bandwidth
    ``p``, where the dense inverse is ``O(n^3)``).
    """
    entries = sparse.coo_matrix(matrix)
    entries.sum_duplicates()
    p = max(int(np.max(entries.col - entries.row, initial=0)), block - 1)
    n = matrix.shape[0]
    band = np.zeros((p + 1, n))
    upper = entries.col >= entries.row
    band[p + entries.row[upper] - entries.col[upper], entries.col[upper]] = entries.data[upper]
    factor = linalg.cholesky_banded(band)
    inverse = np.zeros((n, p + 1))  # inverse[i, d] = Z[i, i + d]
    for i in range(n - 1, -1, -1):
        k = np.arange(i + 1, min(i + p, n - 1) + 1)
        u = factor[p + i - k, k]
        a, b = np.meshgrid(k, k, indexing="ij")
        near = inverse[np.minimum(a, b), np.abs(a - b)]
        off = -(near @ u) / factor[p, i]
        inverse[i, 1:len(k) + 1] = off
        inverse[i, 0] = 1 / factor[p, i] ** 2 - (u @ off) / factor[p, i]
    blocks = np.zeros((n // block, block, block))
    for r in range(block):
        for c in range(block):
            lo, hi = min(r, c), max(r, c)
            blocks[:, r, c] = inverse[np.arange(lo, n, block), hi - lo]
    return blocks


def linearise(predict, x, observed, huber_px, whitening=None, step=1e-6):
    """Residual, numerical Jacobian and Huber weights of observations that each depend on one parameter block.

    Parameters
    ----------
    predict : callable
        (n_groups, d) parameters -> (k, 4) predicted pixels (left x, y, right x, y).
    x : (n_groups, d) ndarray
        Current parameters; d + 1 calls of ``predict`` (all blocks perturbed at once).
    observed : (k, 4) ndarray
        Observed pixels.
    huber_px : float
        Each camera's residual beyond this is down-weighted (Huber).
    whitening : (k, 4, 4) ndarray, optional
        Applied to residual and Jacobian.

    Returns
    -------
    residual : (k, 4) ndarray
    jacobian : (k, 4, d) ndarray
    weight : (k, 4) ndarray
    """
    predicted = predict(x)
    residual = observed - predicted
    jacobian = np.stack([(predict(x + step * np.eye(x.shape[1])[c]) - predicted) / step for c in range(x.shape[1])],
                        axis=2)
    if whitening is not None:
        residual = np.einsum("kij,kj->ki", whitening, residual)
        jacobian = np.einsum("kij,kjc->kic", whitening, jacobian)
    norm = np.linalg.norm(residual.reshape(-1, 2, 2), axis=2)
    weight = np.repeat(np.minimum(1.0, huber_px / np.maximum(norm, 1e-12)), 2, axis=1)
    return residual, jacobian, weight


def _huber_system(predict, x, observed, group, n_groups, huber_px, whitening=None):
    """Gauss-Newton normal equations of independent parameter blocks, summed per block.

    Parameters are those of :func:`linearise`; ``group`` (k,) is each
    observation's block.

    Returns
    -------
    hessian : (n_groups, d, d) ndarray
    gradient : (n_groups, d) ndarray
    """
    residual, jacobian, weight = linearise(predict, x, observed, huber_px, whitening)
    size = x.shape[1]
    hessian = np.zeros((n_groups, size, size))
    gradient = np.zeros((n_groups, size))
    np.add.at(hessian, group, np.einsum("kri,kr,krj->kij", jacobian, weight, jacobian))
    np.add.at(gradient, group, np.einsum("kri,kr,kr->ki", jacobian, weight, residual))
    return hessian, gradient


def refine_poses(model: np.ndarray, pose: np.ndarray, rig: StereoRig, tool_px_left: np.ndarray,
                 tool_px_right: np.ndarray, tool_frame: np.ndarray, marker_index: np.ndarray, *, iterations: int = 5,
                 pixel_sigma_px: float = 0.2, huber_px: float = 0.6, rotation_prior_deg: float = 2.0,
                 free_rotation_prior_deg: float = 30.0, local_weights: bool = True,
                 turn_smoothness_deg: float | None = 0.3, turn_max_step: int = 3,
                 marker_weights: bool = True, return_covariance: bool = False
                 ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Poses re-fitted to the matched markers' pixels in both cameras (Gauss-Newton, all frames at once).

    Triangulated points are far less certain in depth than across the line
    of sight; pixel residuals weigh each direction by what the cameras see.
    With ``marker_weights`` each marker is then weighed by its own observed
    scatter (a dot seen obliquely has a blob centre several times noisier
    than one facing the camera) and the poses re-fitted: the centroid's
    depth, the least certain direction, then comes mostly from the precise
    markers. With ``turn_smoothness_deg`` that fit is one for all frames
    together, the change of the instrument's turning rate from frame to
    frame penalised (a smoothing spline on the rotations, see
    :func:`_turn_chain`): a frame whose dots hardly give its rotation (dots
    nearly on one line; a pair, not at all about its axis) takes it from the
    frames around, the others mostly from their own pixels. Translations stay
    free per frame, so the tremor band of the position is not filtered.

    Parameters
    ----------
    model : (m, 3) ndarray
        Marker positions, model coordinates, mm.
    pose : (n_frames, 4, 4) ndarray
        Warm start, model to left camera (NaN where not tracked).
    rig : StereoRig
    tool_px_left, tool_px_right : (k, 2) ndarray
        Each point's detected (distorted) pixel in each camera.
    tool_frame, marker_index : (k,) int ndarray
        Frame and matched model row (-1 unmatched) of each point.
    iterations : int
        Gauss-Newton steps per pass.
    pixel_sigma_px : float
        Detector noise, px (of every marker without ``marker_weights``; the
        prior of each marker's own scatter with it).
    huber_px : float
        Residual beyond which a camera's observation is down-weighted, px (in
        ``pixel_sigma_px``-equivalent pixels once markers are weighed).
    rotation_prior_deg : float
        Scale of the change of a two-marker frame's roll about the pair's axis
        (which its pixels cannot give) from its warm start, where no
        neighbours give it (outside the turning chain, or a two-marker model).
    free_rotation_prior_deg : float
        Scale of every other rotation change from the warm start, loose (a
        few times the 5-15 degrees by which a warm start fitted in 3D has its
        roll off): the pixels give those.
    local_weights : bool
        With ``marker_weights``: weigh each observation also by its marker's
        jitter over the ``window`` observations around it (see
        :func:`_local_scale`).
    turn_smoothness_deg : float or None
        Scale of the change of the turning rate between consecutive frames,
        degrees per frame squared (at 30 fps, 0.3 is a roll swinging by 7
        degrees at 1 Hz, or by 0.1 degree at 8 Hz);
        None, or a model of two markers: each frame's rotation is its own.
    turn_max_step : int
        Longest step between posed frames that the chain spans, frames.
    marker_weights : bool
        Weigh each marker by the covariance of its residuals (both cameras
        together) over the session, from a first pass.
    return_covariance : bool
        Return also each frame's pose covariance (see :func:`_pose_covariance`).

    Returns
    -------
    pose : (n_frames, 4, 4) ndarray
    covariance : (n_frames, 6, 6) ndarray
        With ``return_covariance``: of a left perturbation of each refined
        pose, (rotation vector in the left camera's coordinates, rad;
        translation, mm), so that ``R' = exp([d_rot]x) R``, ``t' = t +
        d_t``; NaN for frames not refined.
    """
    pose = np.array(pose, dtype=float)
    use = (marker_index >= 0) & np.isfinite(pose[tool_frame]).all((1, 2))
    use &= np.isfinite(tool_px_left).all(1) & np.isfinite(tool_px_right).all(1)
    covariance = np.full((len(pose), 6, 6), np.nan)
    if not use.any():
        return (pose, covariance) if return_covariance else pose
    frames, frame = np.unique(tool_frame[use], return_inverse=True)
    marker = marker_index[use]
    body = model[marker]
    observed = np.hstack([tool_px_left[use], tool_px_right[use]])
    rotation0, translation0 = Rotation.from_matrix(pose[frames, :3, :3]), pose[frames, :3, 3]
    free = np.zeros((len(frames), 6, 6))
    free[:, :3, :3] = (pixel_sigma_px / np.radians(free_rotation_prior_deg)) ** 2 * np.eye(3)
    # Only a pair leaves a direction to the prior, the roll about its axis: pixels give every other one.
    # Markers are matched one to one, so a frame's point count is its marker count.
    count = np.bincount(frame, minlength=len(frames))
    pair = count == 2
    in_pair = np.flatnonzero(pair[frame])
    ends = in_pair[np.argsort(frame[in_pair], kind="stable")].reshape(-1, 2)
    pair_axis = np.zeros((len(frames), 3))
    pair_axis[pair] = body[ends[:, 1]] - body[ends[:, 0]]
    pair_axis[pair] /= np.linalg.norm(pair_axis[pair], axis=1, keepdims=True)
    pair_strength = (pixel_sigma_px / np.radians(rotation_prior_deg)) ** 2
    prior = free + pair_strength * np.pad(np.einsum("fi,fj->fij", *2 * [rotation0.apply(pair_axis)]),
                                          ((0, 0), (0, 3), (0, 3)))

    def predict(state):
        rotation = Rotation.from_rotvec(state[:, :3]) * rotation0
        return project_pair(rig, rotation[frame].apply(body) + translation0[frame] + state[frame, 3:])

    def solve(whitening, prior, chain=None):
        state = np.zeros((len(frames), 6))
        for _ in range(iterations):
            # By hand rather than least_squares (too slow on long videos): the normal equations are 6x6 blocks per
            # frame, coupled only through the chain's band.
            hessian, gradient = _huber_system(predict, state, observed, frame, len(frames), huber_px, whitening)
            gradient -= np.einsum("fij,fj->fi", prior, state)
            normal = hessian + prior + 1e-9 * np.eye(6)
            if chain is None:
                state = state + np.linalg.solve(normal, gradient[..., None])[..., 0]
                continue
            operator, triples, weights = chain
            rotation = Rotation.from_rotvec(state[:, :3]) * rotation0
            gradient = gradient.ravel() - operator.T @ _turn_changes(rotation, triples, weights).ravel()
            state = state + spsolve((sparse.block_diag(normal, format="csr") + operator.T @ operator).tocsc(),
                                    gradient).reshape(-1, 6)
        return state

    whitening = np.tile(np.eye(4), (len(body), 1, 1))
    state = solve(whitening, prior)
    chain = None
    if turn_smoothness_deg and len(model) >= 3:
        chain = _turn_chain(frames, pixel_sigma_px / np.radians(turn_smoothness_deg), turn_max_step)
        # A pair in the chain takes its roll from the frames around; elsewhere it keeps leaning on its warm start.
        in_chain = np.zeros(len(frames), dtype=bool)
        in_chain[chain[1].ravel()] = True
        prior = np.where(in_chain[:, None, None], free, prior)
    if marker_weights:
        residual = observed - predict(state)
        scale = np.ones_like(residual)
        if local_weights:
            scale = _local_scale(residual, marker, frames[frame], pixel_sigma_px)
        whitening = _marker_whitening(scale * residual, marker, len(model), pixel_sigma_px)[marker] * scale[:, None, :]
    if marker_weights or chain is not None:
        state = solve(whitening, prior, chain)
    rotation = Rotation.from_rotvec(state[:, :3]) * rotation0
    pose[frames, :3, :3] = rotation.as_matrix()
    pose[frames, :3, 3] = translation0 + state[:, 3:]
    if not return_covariance:
        return pose
    covariance[frames] = _pose_covariance(predict, state, rotation0, observed, frame, marker, huber_px, whitening,
                                          prior, pixel_sigma_px, frames[frame],
                                          chain_operator=None if chain is None else chain[0])
    return pose, covariance


def _information_from_chain(normal, operator):
    """(n, 6, 6) what the turning chain tells each frame's rotation, as a per-frame prior (rotation block only).

    ``normal`` (n, 6, 6) is each frame's own normal matrix (pixels and
    prior). The chain's frames' rotations are solved together; each frame's
    marginal rotation information, less what its own normal matrix gives, is
    what the frames around add. Positions are marginalised first (they enter
    no other frame).
    """
    n = len(normal)
    own = normal[:, :3, :3] - normal[:, :3, 3:] @ np.linalg.solve(normal[:, 3:, 3:], normal[:, 3:, :3])
    rotation_columns = (6 * np.arange(n)[:, None] + np.arange(3)).ravel()
    coupled = operator[:, rotation_columns]
    marginal = _inverse_diagonal_blocks(sparse.block_diag(own, format="csr") + coupled.T @ coupled, 3)
    added = np.linalg.inv(marginal) - own
    information = np.zeros((n, 6, 6))
    information[:, :3, :3] = 0.5 * (added + added.transpose(0, 2, 1))
    return information


def _pose_covariance(predict, state, rotation0, observed, frame, marker, huber_px, whitening, prior, pixel_sigma_px,
                     frame_index, chain_operator=None):
    """(n, 6, 6) covariance of each frame's refined pose, left perturbation (rad, mm), from the final normal matrix.

    A sandwich ``A^-1 (sum_k G_k^T S_j G_k + s^2 P) A^-1``, ``A`` the normal
    matrix with its prior ``P`` (units of ``s = pixel_sigma_px``), ``G_k``
    each observation's Huber-weighted whitened Jacobian and ``S_j`` its
    marker's whitened noise (4, 4): ``s^2 A^-1`` alone holds only were each
    marker's whitened noise exactly ``s^2 I``, and it is not (the whitening
    comes from a first pass's residuals, its shrinkage and its local
    jitter; measured 1-7 ``s^2`` per component, depth most). ``S_j`` is
    half the second moment of the marker's whitened residuals' differences
    between consecutive frames (``frame_index`` (k,)), or the second moment
    of the residuals themselves for a marker with fewer than ten such
    pairs, each residual first scaled by ``(I - h_kk)^-1/2``, ``h_kk`` its
    (4, 4) leverage: a frame's residuals are smaller than its noise by the
    share its six parameters absorb (half with three markers). Pooled in
    whitened units, each observation's local weight included; pooled in
    pixels instead, the depth noise of moving rendered sessions came out
    1.1-1.5 times too large (a dot turning away is noisier while it is
    turned). Each block is the frame's own: what the turning chain
    (``chain_operator``, see :func:`_turn_chain`) adds to a frame's rotation
    enters as a prior (see :func:`_information_from_chain`), but the
    correlation it leaves between neighbouring frames' errors is ignored.
    """
    n = len(state)
    residual, jacobian, weight = linearise(predict, state, observed, huber_px, whitening)
    root = np.sqrt(weight)
    g = root[..., None] * jacobian
    hessian = np.zeros((n, 6, 6))
    np.add.at(hessian, frame, np.einsum("kri,krj->kij", g, g))
    if chain_operator is not None:
        prior = prior + _information_from_chain(hessian + prior + 1e-9 * np.eye(6), chain_operator)
    normal_inverse = np.linalg.inv(hessian + prior + 1e-9 * np.eye(6))
    leverage = np.einsum("kri,kij,ksj->krs", g, normal_inverse[frame], g)
    value, vector = np.linalg.eigh(np.eye(4) - leverage)
    # A residual whose leverage is nearly one says little of its noise: capped rather than blown up.
    unlever = np.einsum("kab,kb,kcb->kac", vector, 1 / np.sqrt(np.clip(value, 0.05, None)), vector)
    corrected = np.einsum("kab,kb->ka", unlever, root * residual)
    n_markers = int(marker.max()) + 1
    noise = np.zeros((n_markers, 4, 4))
    np.add.at(noise, marker, np.einsum("ka,kb->kab", corrected, corrected))
    noise /= np.maximum(np.bincount(marker, minlength=n_markers), 1)[:, None, None]
    # Where a marker is seen in consecutive frames, from their differences instead: blind to the slowly varying
    # residual a moving instrument's model error leaves, which is not frame-to-frame (tremor band) noise; on rendered
    # moving sessions the raw moment over-predicted the depth noise 1.1-2.0 times.
    order = np.lexsort((frame_index, marker))
    m, f, c = marker[order], frame_index[order], corrected[order]
    run = (m[1:] == m[:-1]) & (f[1:] - f[:-1] == 1)
    change = (c[1:] - c[:-1])[run]
    counts = np.bincount(m[1:][run], minlength=n_markers)
    fast = np.zeros((n_markers, 4, 4))
    np.add.at(fast, m[1:][run], np.einsum("ka,kb->kab", change, change) / 2)
    enough = counts >= 10
    noise[enough] = fast[enough] / counts[enough, None, None]
    meat = np.zeros((n, 6, 6))
    np.add.at(meat, frame, np.einsum("kri,krs,ksj->kij", g, noise[marker], g))
    covariance = normal_inverse @ (meat + pixel_sigma_px ** 2 * prior) @ normal_inverse
    # From the solver's rotation vector (applied before rotation0) to a left perturbation of the final rotation.
    step = 1e-7
    final = Rotation.from_rotvec(state[:, :3]) * rotation0
    to_left = np.tile(np.eye(6), (n, 1, 1))
    for column in range(3):
        turned = Rotation.from_rotvec(state[:, :3] + step * np.eye(3)[column]) * rotation0
        to_left[:, :3, column] = (turned * final.inv()).as_rotvec() / step
    return to_left @ covariance @ to_left.transpose(0, 2, 1)
