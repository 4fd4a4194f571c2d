"""A deliberately naive reference of the horizon rules, written from the spec text only.

Sources: ``docs/method.md`` (GeoAAC, Eqs. 2-13; MS; SA)
(MS and SA). Nothing here imports :mod:`geoaac_gym`: every quantity is computed with plain
Python loops over scalars, rotations use 3x3 matrices (Rodrigues' formula) instead of the
package's quaternions, the quantile is interpolated by hand. It is slow on purpose and only
meant for the small inputs of the tests, which compare it with the vectorised package.

Each function returns a dict of every intermediate quantity, plus ``fragile``: ``True`` when
a discrete decision of the rule sits within floating-point noise of its threshold (e.g.
``k_hat`` within 1e-9 of a half-integer), where two correct implementations that round
differently may legitimately disagree. The tests accept a disagreement only in that case.

>>> [round(w * 26, 12) for w in weights_reference(3)]     # w = 25/26, 27/26
[25.0, 27.0]
>>> r = boundary_reference([1.0, 1.0, 3.0, 3.0], eps=0.0)  # F = 0, 0, 1, 1
>>> r["k_hat"], r["k50"], r["fragile"]                     # 2.5 rounds half up
(2.5, 3, False)
"""

from __future__ import annotations

import math

EPS = 1e-8
TIE = 1e-9  # distance to a threshold below which a discrete choice is called fragile


def _tolist(x):
    return (
        x.tolist()
        if hasattr(x, "tolist")
        else [_tolist(v) for v in x]
        if isinstance(x, (list, tuple))
        else x
    )


# --- GeoAAC --------------------------------------------------------------------------------


def weights_reference(T):
    """Eq. 4 with s̄_t = (s_t + s_{t+1}) / 2 and s_t = t / T, normalised by the mean."""
    raw = []
    for t in range(T - 1):
        s_t = t / T
        s_next = (t + 1) / T
        mid = (s_t + s_next) / 2.0
        raw.append(mid * (1.0 - mid) * (1.0 - mid))
    if not raw:
        return []
    mean = sum(raw) / len(raw)
    return [x / mean for x in raw]


def profile_reference(velocities, times=None, corrected=True, eps=EPS):
    """Eqs. 2-6: returns (profile U~_1..U~_H, b[t][k-1], weights)."""
    v = _tolist(velocities)
    T = len(v)
    H = len(v[0])
    D = len(v[0][0])
    tau = [t / T for t in range(T)] if times is None else [float(x) for x in _tolist(times)]
    w = weights_reference(T) if corrected else [1.0] * (T - 1)
    b = []
    for t in range(T - 1):
        dtau = abs(tau[t + 1] - tau[t])
        row = []
        for k in range(1, H + 1):
            total = 0.0
            for i in range(k):
                for d in range(D):
                    diff = (v[t + 1][i][d] - v[t][i][d]) / (dtau + eps)
                    total += diff * diff
            row.append(math.sqrt(total))
        b.append(row)
    profile = []
    for k in range(1, H + 1):
        numerator = 0.0
        for t in range(T - 1):
            numerator += w[t] * b[t][k - 1]
        denominator = 0.0
        for t in range(T):
            sq = 0.0
            for i in range(k):
                for d in range(D):
                    sq += v[t][i][d] * v[t][i][d]
            denominator += math.sqrt(sq)
        profile.append(T * numerator / (denominator + eps))
    return profile, b, w


def boundary_reference(profile, eps=EPS):
    """Eqs. 7-10 on a profile list: r, e, F (None when Σe = 0), k_hat, k50, fragile."""
    profile = [float(x) for x in _tolist(profile)]
    H = len(profile)
    r = [(profile[k] - profile[k - 1]) / (abs(profile[k - 1]) + eps) for k in range(1, H)]
    e = [x if x > 0 else 0.0 for x in r]
    total = sum(e)
    if total == 0:
        return {"r": r, "e": e, "F": None, "k_hat": float(H), "k50": H, "fragile": False}
    F = [0.0]
    running = 0.0
    for x in e:
        running += x
        F.append(running / total)
    k = next(j for j in range(1, H + 1) if F[j - 1] >= 0.5)  # 1-based k
    if F[k - 1] == 0.5:
        k_hat = float(k)
    else:
        k_hat = (k - 1) + (0.5 - F[k - 2]) / (F[k - 1] - F[k - 2])
    k50 = math.floor(k_hat + 0.5)
    # Fragile: k_hat at a half-integer, F at 0.5 (a plateau there moves k_hat by a whole
    # step), or growth so small (ε-scale) that rounding in the 16th digit of U~ moves F.
    # A single positive e_k (F jumps from exactly 0 to exactly 1) puts k_hat exactly on k - 1/2
    # in any implementation: that half-integer is not fragile.
    jump = F[k - 2] == 0.0 and F[k - 1] == 1.0
    fragile = (
        (abs(k_hat + 0.5 - round(k_hat + 0.5)) < TIE and not jump)
        or any(0 < abs(f - 0.5) < TIE for f in F)
        or total < 1e-6
    )
    return {"r": r, "e": e, "F": F, "k_hat": k_hat, "k50": k50, "fragile": fragile}


def rotation_matrix(rotvec):
    """Rodrigues: R = I + sin θ K + (1 - cos θ) K² for the unit axis of ``rotvec``."""
    x, y, z = (float(c) for c in rotvec)
    theta = math.sqrt(x * x + y * y + z * z)
    eye = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    if theta == 0.0:
        return eye
    ux, uy, uz = x / theta, y / theta, z / theta
    K = [[0.0, -uz, uy], [uz, 0.0, -ux], [-uy, ux, 0.0]]
    K2 = matmul(K, K)
    s, c = math.sin(theta), 1.0 - math.cos(theta)
    return [[eye[i][j] + s * K[i][j] + c * K2[i][j] for j in range(3)] for i in range(3)]


def matmul(A, B):
    return [[sum(A[i][m] * B[m][j] for m in range(3)) for j in range(3)] for i in range(3)]


def rotation_angle(R):
    """The angle in [0, π] of a rotation matrix, from its trace and skew part."""
    cos2 = R[0][0] + R[1][1] + R[2][2] - 1.0  # 2 cos θ
    sx, sy, sz = R[2][1] - R[1][2], R[0][2] - R[2][0], R[1][0] - R[0][1]
    sin2 = math.sqrt(sx * sx + sy * sy + sz * sz)  # 2 sin θ
    return math.atan2(sin2, cos2)


def composed_angle(rotvecs):
    """angle(R(a_k) ⋯ R(a_1)): a_1 is applied first."""
    R = rotation_matrix([0.0, 0.0, 0.0])
    for a in rotvecs:
        R = matmul(rotation_matrix(a), R)
    return rotation_angle(R)


def motion_reference(actions, translation=(0, 1, 2), rotation=()):
    """Eq. 11: ‖Σ_k a_k[trans]‖ + angle(R(a_H[rot]) ⋯ R(a_1[rot])); the gripper never counts."""
    actions = _tolist(actions)
    net = [sum(a[i] for a in actions) for i in translation]
    motion = math.sqrt(sum(x * x for x in net))
    if rotation:
        motion += composed_angle([[a[i] for i in rotation] for a in actions])
    return motion


def k_motion_reference(motion, H, k_min, alpha):
    """Eqs. 12-13 with k_min clamped to [1, H]; also the unrounded value."""
    k_min = min(max(k_min, 1), H)
    q = min(motion / alpha, 1.0)
    raw = k_min + (1.0 - q) * (H - k_min)
    return math.floor(raw + 0.5), q, raw


def geoaac_reference(
    actions,
    velocities,
    times=None,
    translation=(0, 1, 2),
    rotation=(),
    k_min=4,
    alpha=3.0,
    corrected=True,
    motion_bound=True,
    eps=EPS,
):
    """The whole GeoAAC rule: ``horizon = max(k50, k_motion)`` in [1, H]."""
    actions = _tolist(actions)
    velocities = _tolist(velocities)
    H = len(actions)
    T = len(velocities)
    if T == 1:
        return {"horizon": H, "reason": "T=1", "fragile": False}
    profile, b, w = profile_reference(velocities, times, corrected, eps)
    out = boundary_reference(profile, eps)
    out.update(profile=profile, b=b, w=w)
    if motion_bound:
        motion = motion_reference(actions, translation, rotation)
        k_motion, q, raw = k_motion_reference(motion, H, k_min, alpha)
        out.update(motion=motion, q=q, k_motion=k_motion)
        out["fragile"] = out["fragile"] or abs(raw + 0.5 - round(raw + 0.5)) < TIE
        horizon = max(out["k50"], k_motion)
    else:
        horizon = out["k50"]
    out["horizon"] = min(max(horizon, 1), H)
    return out


# --- MS ------------------------------------------------------------------------------------


def det_reference(M):
    """Determinant by Gaussian elimination with partial pivoting."""
    n = len(M)
    A = [row[:] for row in M]
    det = 1.0
    for col in range(n):
        pivot = max(range(col, n), key=lambda i: abs(A[i][col]))
        if A[pivot][col] == 0.0:
            return 0.0
        if pivot != col:
            A[col], A[pivot] = A[pivot], A[col]
            det = -det
        det *= A[col][col]
        for i in range(col + 1, n):
            f = A[i][col] / A[col][col]
            for j in range(col, n):
                A[i][j] -= f * A[col][j]
    return det


def gaussian_entropy_reference(X, ridge=1e-6):
    """½[d ln(2πe) + ln det(Σ + ridge·I)], Σ with ddof = 1, for X a list of N d-vectors."""
    N, d = len(X), len(X[0])
    mean = [sum(x[i] for x in X) / N for i in range(d)]
    cov = [
        [sum((x[i] - mean[i]) * (x[j] - mean[j]) for x in X) / (N - 1) for j in range(d)]
        for i in range(d)
    ]
    for i in range(d):
        cov[i][i] += ridge
    det = det_reference(cov)
    if det <= 0:
        return -math.inf
    return 0.5 * (d * math.log(2 * math.pi * math.e) + math.log(det))


def bernoulli_entropy_reference(values):
    p = sum(1 for x in values if x > 0) / len(values)
    p = min(max(p, 1e-9), 1 - 1e-9)
    return -(p * math.log(p) + (1 - p) * math.log(1 - p))


def prefix_motion_reference(actions, translation=(0, 1, 2), rotation=(), gripper=None):
    """m_k for k = 1..H (MS step 5): prefix translation + prefix angle + 0.2 once toggled."""
    actions = _tolist(actions)
    out = []
    for k in range(1, len(actions) + 1):
        m = motion_reference(actions[:k], translation, rotation)
        if gripper is not None:
            closed = [a[gripper] > 0 for a in actions[:k]]
            m += 0.2 * int(any(closed[i] != closed[i - 1] for i in range(1, k)))
        out.append(m)
    return out


def ms_reference(
    samples,
    actions=None,
    translation=(0, 1, 2),
    rotation=(),
    gripper=None,
    low=None,
    high=None,
    move_threshold=3.0,
    executed_sample="first",
):
    """MS (docs/method.md, steps 1-5). ``k_ent_candidates``: every k_ent a tie allows.

    ``executed_sample`` is the index of the sample nearest the mean chunk, or the set of the
    indices that tie for nearest (different samples at the same distance).
    """
    samples = _tolist(samples)
    N, H, D = len(samples), len(samples[0]), len(samples[0][0])
    if N < 2:
        raise ValueError("N >= 2 needed")
    norm = [[list(step) for step in s] for s in samples]
    if low is not None:
        low, high = _tolist(low), _tolist(high)
        for d in range(D):
            if math.isfinite(low[d]) and math.isfinite(high[d]):
                for n in range(N):
                    for h in range(H):
                        x = samples[n][h][d]
                        norm[n][h][d] = 2 * (x - low[d]) / (high[d] - low[d]) - 1
    entropy = []
    for h in range(H):
        e = 0.0
        if translation:
            e += gaussian_entropy_reference(
                [[norm[n][h][i] for i in translation] for n in range(N)]
            )
        if rotation:
            e += gaussian_entropy_reference([[norm[n][h][i] for i in rotation] for n in range(N)])
        if gripper is not None:
            e += bernoulli_entropy_reference([norm[n][h][gripper] for n in range(N)])
        entropy.append(e)
    prefix = [sum(entropy[:k]) / k for k in range(1, H + 1)]
    rises = [prefix[k] - prefix[k - 1] for k in range(1, H)]  # index i <-> k = i + 1
    if H == 1:
        k_ent, candidates = 1, {1}
    else:
        finite = [x if math.isfinite(x) else -math.inf for x in rises]
        best = max(finite)
        first = finite.index(best)
        k_ent = max(first + 1, 2)
        candidates = {
            max(i + 1, 2)
            for i, x in enumerate(finite)
            if math.isfinite(best) and x >= best - TIE * max(1.0, abs(best))
        } or {k_ent}
    if executed_sample == "mean":
        mean = [[sum(s[h][d] for s in samples) / N for d in range(D)] for h in range(H)]
        dist = [
            math.sqrt(sum((s[h][d] - mean[h][d]) ** 2 for h in range(H) for d in range(D)))
            for s in samples
        ]
        index = dist.index(min(dist))
        executed = samples[index]
        # another sample as near (N = 2 always ties: the mean is the midpoint)
        tied = [i for i, x in enumerate(dist) if x - dist[index] <= TIE * max(1.0, dist[index])]
        if len({tuple(map(tuple, samples[i])) for i in tied}) > 1:
            index = set(tied)
    else:
        index = None
        executed = samples[0] if actions is None else _tolist(actions)
    movement = prefix_motion_reference(executed, translation, rotation, gripper)
    k_move = next((k for k in range(2, H + 1) if movement[k - 1] > move_threshold), H)
    move_fragile = any(abs(m - move_threshold) < TIE for m in movement[1:])
    return {
        "entropy": entropy,
        "prefix_entropy": prefix,
        "rises": rises,
        "k_ent": k_ent,
        "k_ent_candidates": candidates,
        "movement": movement,
        "k_move": k_move,
        "executed_sample": index,
        "horizon": max(k_move, k_ent),
        "move_fragile": move_fragile,
        "fragile": move_fragile or len(candidates) > 1 or isinstance(index, set),
    }


# --- SA ------------------------------------------------------------------------------------


def quantile_reference(values, q):
    """Linear interpolation between order statistics at position q·(n - 1)."""
    s = sorted(values)
    pos = q * (len(s) - 1)
    lo = math.floor(pos)
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (pos - lo) * (s[hi] - s[lo])


def pointer_reference(A, hold_threshold=0.3, run_length=1, entropy_quantile=0.9):
    """Pointer(A) of docs/method.md (SA): (mu, stop, fragile)."""
    A = _tolist(A)
    H = len(A)
    rows = []
    for row in A:
        total = sum(row) + 1e-12
        rows.append([x / total for x in row])
    mu = []
    for row in rows:
        m = 0.0
        for j, x in enumerate(row):
            m += j * x
        mu.append(m if not mu else max(m, mu[-1]))
    ent = []
    for row in rows:
        e = 0.0
        for x in row:
            e -= x * math.log(max(x, 1e-12))
        ent.append(e / math.log(H))
    threshold = quantile_reference(ent, min(entropy_quantile, 0.999))
    reliable = [e <= threshold for e in ent]
    delta = [mu[0]] + [mu[i] - mu[i - 1] for i in range(1, H)]
    holding = [reliable[i] and delta[i] < hold_threshold for i in range(H)]
    stop = H - 1
    for i in range(H - run_length + 1):
        if all(holding[i : i + run_length]):
            stop = i
            break
    # μ and Δμ carry rounding errors of ~H²·1e-16; entropies of rows that hold the same
    # values in another order may differ in the last bit, on either side of the quantile.
    fragile = any(abs(d - hold_threshold) < 1e-12 for d in delta) or any(
        0 < abs(e - threshold) < 1e-12 for e in ent
    )
    return mu, stop, fragile


def sa_reference(A, hold_threshold=0.3, run_length=1, entropy_quantile=0.9):
    """SA's forward/backward rule of docs/method.md."""
    A = _tolist(A)
    H = len(A)
    if H == 1:
        return {"horizon": 1, "fragile": False}
    args = (hold_threshold, run_length, entropy_quantile)
    mu_f, stop_f, frag_f = pointer_reference(A, *args)
    flipped = [row[::-1] for row in A[::-1]]
    mu_r, stop_r, frag_r = pointer_reference(flipped, *args)
    mu_b = [H - 1 - m for m in mu_r][::-1]
    n_f = min(max(math.floor(mu_f[stop_f]) + 1, 1), H)
    n_b = min(max(math.floor(mu_b[max(H - 1 - stop_r, 0)]) + 1, 1), H)
    gaps = [mu_b[i] - mu_f[i] for i in range(H)]
    meet = any(g <= 1.0 for g in gaps)
    horizon = H if (n_f + n_b >= H and meet) else n_f
    used = (mu_f[stop_f], mu_b[max(H - 1 - stop_r, 0)])
    fragile = (
        frag_f
        or frag_r
        or any(0 < abs(m - round(m)) < 1e-13 for m in used)
        or any(abs(g - 1.0) < 1e-12 for g in gaps)
    )
    return {
        "mu_f": mu_f,
        "mu_b": mu_b,
        "stop_f": stop_f,
        "stop_b": stop_r,
        "N_f": n_f,
        "N_b": n_b,
        "horizon": horizon,
        "fragile": fragile,
    }
