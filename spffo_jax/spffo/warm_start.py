"""Labels to start EM from (`Config.init`): what the demos' actions leave unexplained, clustered.

EM from a random initialisation can miss a hidden variable whose solution has far more
likelihood: on `synthetic.hidden_stage` (K = 3, 64 demos) it recovered the stage at 0.47 from
every random start, while started from the true stage it kept it at 0.94 with a held-out
log-likelihood of 0.60 per step against 0.11. Every random start begins symmetric (all
heads near the same action), and the stage shows only in a noisy action component, so the
symmetry breaks along whatever the heads happen to fit first.

`residual_clusters` breaks it with the data: a linear least-squares fit of the action on the
observation explains what a Markov policy can, and k-means on what is left, per step, groups
the steps by the action's unexplained offset. Those per-step labels are noisy (one step of a
hidden command says little); the warm start only has to put the heads in the right basin,
and EM then uses the options' persistence to clean them up.

`linear_hmm` goes one step further and uses that persistence before any network is trained:
a switching linear regression, an HMM whose option k emits a_t ~ N(W_k [s_t, 1], diag var_k),
fitted by exact EM (the library's forward-backward for the E-step, weighted least squares for
the M-step), started from the residual clusters. It is SPFFO with linear heads and a
state-independent pi_H, so its optima are cheap to find: on the recovery benchmark's hidden
stage it reaches 0.96-0.98 of the true stage where k-means of the residuals gets 0.68-0.84
(results/recovery_labels.md). Its labels start restart 0 of every seed (`Config.init`), the other
restarts start at random, and the held-out likelihood chooses (loop.run), so a problem whose
modes are not linear in the state loses nothing but one restart.

`piece_mixture` is the start for options that persist (`Config.min_dwell`): one option per
piece of the dwell's length, a mixture of linear regressions over pieces rather than an HMM
over steps, because the HMM switches at motion phases however sticky its transitions are.

The residuals are not rescaled per action dimension: a dimension that only carries noise
would weigh as much as the one the hidden variable moves, and k-means would split the noise.
Actions with very different units need scaling by their user first.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from spffo_jax import inference
from spffo_jax.data import Demonstrations

#: The values of Config.init: where restart 0 of each seed starts EM ("auto": every restart
#: its own start, AUTO_STARTS in turn).
INITS = ("random", "residual_clusters", "linear_hmm", "piece_mixture", "decision_points", "auto")
#: Config.init = "auto": restart r of each seed starts from AUTO_STARTS[r % 4], and the
#: validation score chooses among them (loop.run), so no task needs to be told which start suits
#: it. Why these: each is the start that reaches one kind of hidden variable and none reaches
#: all (results/README.md): linear_hmm modes that switch with the state (the recovery
#: benchmark), decision_points a choice remembered from far back (patrol), piece_mixture a
#: variable that holds for long pieces (cue), random whatever none of them assumes.
AUTO_STARTS = ("linear_hmm", "decision_points", "piece_mixture", "random")
#: decision_points' run thresholds, fractions of its top spread (decision_runs: low, high).
DECISION_THRESHOLDS = (0.2, 0.45)
#: k-means seeds of each kind of cluster that `linear_hmm` runs EM from.
LINEAR_HMM_INITS = 4


def residual_clusters(ds: Demonstrations, num_options: int, seed: int = 0, iters: int = 100) -> np.ndarray:
    """int [N, T] labels in [0, num_options): k-means (k-means++ seeding, `seed`) of the
    residuals of the least-squares fit of act on (obs, 1) over valid steps; 0 on padding."""
    mask = np.asarray(ds.mask, bool)
    x = np.asarray(ds.obs, np.float64)[mask]
    y = np.asarray(ds.act, np.float64)[mask]
    x = np.concatenate([x, np.ones((len(x), 1))], axis=1)
    coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    labels = kmeans(y - x @ coef, num_options, np.random.default_rng(seed), iters)
    out = np.zeros(mask.shape, np.int32)
    out[mask] = labels
    return out


def kmeans(points: np.ndarray, k: int, rng: np.random.Generator, iters: int = 100) -> np.ndarray:
    """Lloyd's k-means from k-means++ seeds: int [n] cluster of each point, every cluster
    non-empty (`_fill_empty`). Fewer distinct points than k is an error: some cluster would
    have to be empty or split identical points."""
    n = len(points)
    if not 1 <= k <= n:
        raise ValueError(f"kmeans: need 1 <= k <= {n} points, got k = {k}")
    distinct = len(np.unique(points.reshape(n, -1), axis=0))
    if distinct < k:
        raise ValueError(f"kmeans: {distinct} distinct points, fewer than k = {k} clusters")
    centres = [points[rng.integers(n)]]
    for _ in range(1, k):
        d2 = np.min(((points[:, None] - np.asarray(centres)[None]) ** 2).sum(-1), axis=1)
        centres.append(points[rng.choice(n, p=d2 / d2.sum())] if d2.sum() > 0 else points[rng.integers(n)])
    centres = np.asarray(centres)
    labels = np.full(n, -1)
    for _ in range(iters):
        d2 = ((points[:, None] - centres[None]) ** 2).sum(-1)
        new = _fill_empty(points, d2.argmin(1), d2.min(1), k)
        if (new == labels).all():
            break
        labels = new
        centres = np.stack([points[labels == j].mean(0) for j in range(k)])
    return labels


def _fill_empty(points: np.ndarray, labels: np.ndarray, nearest: np.ndarray, k: int) -> np.ndarray:
    """`labels` with each empty cluster given the point farthest from every centre so far
    (`nearest`: squared distances to the nearest centre), taken from a cluster that keeps
    another point. Each pick becomes a centre for the next one, so two empty clusters never
    share a point (nor a copy of it). A cluster of two or more points exists while one is
    empty (n >= k), so every cluster ends non-empty."""
    labels, nearest = labels.copy(), nearest.copy()
    counts = np.bincount(labels, minlength=k)
    for j in np.flatnonzero(counts == 0):
        movable = np.flatnonzero(counts[labels] > 1)
        far = movable[nearest[movable].argmax()]
        counts[labels[far]] -= 1
        labels[far], counts[j] = j, 1
        nearest = np.minimum(nearest, ((points - points[far]) ** 2).sum(-1))
    return labels


def restart_starts(init: str, restarts: int) -> tuple[str, ...]:
    """The start of each of a seed's `restarts` restarts under Config.init = `init`: restart 0
    from `init` and the others at random, or AUTO_STARTS in turn for "auto"."""
    if init not in INITS:
        raise ValueError(f"init: {init!r} is not one of {INITS}")
    if init == "auto":
        return tuple(AUTO_STARTS[r % len(AUTO_STARTS)] for r in range(restarts))
    return (init,) + ("random",) * (restarts - 1)


def labels_for(init: str, ds: Demonstrations, num_options: int, seed: int = 0,
               dwell: float | None = None, decision: tuple[float, float] = DECISION_THRESHOLDS,
               memo: dict | None = None) -> np.ndarray | None:
    """The warm start `init` (one of INITS) of `ds`: int [N, T] labels, or None for "random".
    `dwell` (Config.min_dwell) is piece_mixture's piece length, 10 steps without one; `decision`
    (Config.decision_thresholds) decision_points' (low, high); `memo` linear_hmm's or
    piece_mixture's, to share their EMs between the seeds of one fit."""
    if init not in INITS or init == "auto":
        raise ValueError(f"init: {init!r} is not one of {tuple(i for i in INITS if i != 'auto')} "
                         "(\"auto\" names one start per restart: restart_starts)")
    if init == "random":
        return None
    if init == "piece_mixture":
        return piece_mixture(ds, num_options, seed, int(dwell) if dwell else 10, memo=memo)
    if init == "decision_points":
        return decision_points(ds, num_options, seed, low=decision[0], high=decision[1])
    if init == "linear_hmm":
        return linear_hmm(ds, num_options, seed, memo=memo)
    return residual_clusters(ds, num_options, seed)


def action_spread(ds: Demonstrations, neighbours: int = 30) -> np.ndarray:
    """float [N, T]: how much the actions of the `neighbours` nearest steps of *other* demos
    (in the observation, each dimension scaled by its std) vary: the summed variance of
    their actions; 0 on padding. A flat policy's uncertainty, model-free: where it is large
    the demos act differently from the same state, so something the state does not show
    decides. Steps of the same demo are left out because a demo's own slow steps (a wait)
    would fill the neighbourhood with one action."""
    from scipy.spatial import cKDTree  # a dependency (pyproject); only this start needs it

    mask = np.asarray(ds.mask, bool)
    obs, act = np.asarray(ds.obs, np.float64)[mask], np.asarray(ds.act, np.float64)[mask]
    traj = np.broadcast_to(np.arange(mask.shape[0])[:, None], mask.shape)[mask]
    if len(np.unique(traj)) < 2:
        raise ValueError("action_spread: needs at least two demos with valid steps (neighbours come from other demos)")
    x = obs / np.where(obs.std(0) > 0, obs.std(0), 1.0)
    tree = cKDTree(x)
    spread = np.empty(len(x))
    block = 8192  # queries at a time: the neighbours' actions of every step at once would not fit
    for start in range(0, len(x), block):
        rows = slice(start, start + block)
        idx = tree.query(x[rows], k=min(4 * neighbours, len(x)))[1]  # 4x: room for the own demo's steps
        use = traj[idx] != traj[rows, None]
        use &= np.cumsum(use, axis=1) <= neighbours
        count = np.maximum(use.sum(1), 1)
        mean = (act[idx] * use[..., None]).sum(1) / count[:, None]
        spread[rows] = ((act[idx] - mean[:, None]) ** 2 * use[..., None]).sum((1, 2)) / count
    out = np.zeros(mask.shape)
    out[mask] = spread
    return out


def decision_points(ds: Demonstrations, num_options: int, seed: int = 0, neighbours: int = 30,
                    top: float = 0.99, low: float = DECISION_THRESHOLDS[0], high: float = DECISION_THRESHOLDS[1],
                    max_gap: int = 2) -> np.ndarray:
    """int [N, T] labels: each step labelled with the choice the demo makes at its *next*
    decision; 0 on padding. An option is then what must be remembered until the choice.

    The clearest decisions are the steps whose `action_spread` is above its `top` quantile
    over all valid steps (so decisions must take at least 1 - `top` of the steps), and the
    choices are `num_options` k-means clusters of their actions. That quantile's spread S also
    sets the scale of the rest: a decision is a run of steps whose spread stays above `low` S
    and peaks above `high` S (a place where the demos, from the same state, act differently),
    and it takes the cluster nearest its spread-weighted mean action (a gap of up to `max_gap`
    steps below `low` S does not end a run; 2, the rule the thresholds were chosen with: 0.860
    of patrol's next target, 0.857 with 3). Fractions of S, not
    further quantiles, so that demos whose decisions are rare and sharp do not promote noise
    to decisions. The steps after a demo's last decision take its
    label (nothing follows to name). Why hindsight: on patrol the choice at the junction
    names the next target, and the option that carries it must hold from the last visit,
    far back, on states where nothing differs by target, which is why the starts that cluster
    what happens *at* a step (residuals, windows, linear regimes) matched it at 0.36-0.59 and
    these labels at 0.86 (results/README.md)."""
    mask = np.asarray(ds.mask, bool)
    act = np.asarray(ds.act, np.float64)
    spread, tp, decisions = decision_runs(ds, neighbours, top, low, high, max_gap)
    clear = mask & (spread > tp)
    if clear.sum() < num_options:
        raise ValueError(f"decision_points: {int(clear.sum())} steps above the top spread quantile, "
                         f"fewer than {num_options} options")
    choice = kmeans(act[clear], num_options, np.random.default_rng(seed))
    centres = np.stack([act[clear][choice == k].mean(0) for k in range(num_options)])
    out = np.zeros(mask.shape, np.int32)
    for n, runs in enumerate(decisions):
        events = []
        for r in runs:
            w = spread[n, r]
            mean = (act[n, r] * w[:, None]).sum(0) / w.sum()
            events.append((r[-1], int(((centres - mean) ** 2).sum(1).argmin())))
        for end, k in reversed(events):  # backwards: each step takes the next decision's choice
            out[n, :end + 1] = k
        if events:
            out[n, events[-1][0] + 1:] = events[-1][1]
        out[n, ~mask[n]] = 0
    return out


def decision_runs(ds: Demonstrations, neighbours: int = 30, top: float = 0.99, low: float = DECISION_THRESHOLDS[0],
                  high: float = DECISION_THRESHOLDS[1],
                  max_gap: int = 2) -> tuple[np.ndarray, float, list[list[np.ndarray]]]:
    """decision_points' rule (its docstring has the why of each threshold), shared with
    pieces.memory_window: (action_spread [N, T], S its `top` quantile over valid steps, per demo
    its decisions: runs of steps whose spread stays above `low` S, gaps of up to `max_gap` steps
    bridged, and peaks above `high` S)."""
    mask = np.asarray(ds.mask, bool)
    spread = action_spread(ds, neighbours)
    tp = float(np.quantile(spread[mask], top))
    out = []
    for n in range(mask.shape[0]):
        steps = np.flatnonzero(mask[n] & (spread[n] > low * tp))
        runs = np.split(steps, np.flatnonzero(np.diff(steps) > max_gap + 1) + 1) if steps.size else []
        out.append([r for r in runs if spread[n, r].max() >= high * tp])
    return spread, tp, out


def piece_mixture(ds: Demonstrations, num_options: int, seed: int = 0, window: int = 10,
                  inits: int = LINEAR_HMM_INITS, iters: int = 100, ridge: float = 1e-3,
                  memo: dict | None = None) -> np.ndarray:
    """int [N, T] labels: one option per `window`-step piece (the whole trajectory when window >= T),
    from a mixture of linear regressions over pieces, a_t ~ N(W_k [s_t, 1], diag var_k) for every
    step of a piece of option k, fitted by EM from `inits` k-means seeds of `window_clusters`
    and kept from the one of highest likelihood; 0 on padding.

    The warm start for options that persist (Config.min_dwell): `linear_hmm`'s transitions are
    a soft prior, and where motion phases explain the actions better it switches at them
    however sticky it is made (on the cue demos, its stay fixed at 0.999 in a prototype: 0.36 of
    the cue). Here a
    piece cannot switch, so the only way to explain more is to sort the pieces: on cue, whole
    trials, 0.98 of the cue from window_clusters' 0.66 (results/README.md). `memo`: as linear_hmm's,
    each EM by k-means seed."""
    mask, x, act = _design(ds)
    piece, count = _pieces(mask, window)
    xv, yv, memo = x[mask], act[mask], {} if memo is None else memo
    for i in range(inits):
        if seed + i not in memo:
            memo[seed + i] = _piece_mixture_em(ds, xv, yv, piece, count, num_options, seed + i, window, iters, ridge)
    best = max((memo[seed + i] for i in range(inits)), key=lambda f: f[1])[0]
    out = np.zeros(mask.shape, np.int32)
    out[mask] = best[piece]
    return out


def _piece_mixture_em(ds, xv, yv, piece, count, num_options, seed, window, iters, ridge):
    """(option of each piece, log-likelihood) of piece_mixture's EM from one k-means seed."""
    floor = _var_floor(yv)
    start = window_clusters(ds, num_options, seed, window)[np.asarray(ds.mask, bool)]
    resp = np.zeros((count.size, num_options))
    resp[piece, start] = 1.0  # a piece's steps share their window cluster
    for _ in range(iters):
        piece_ll = np.zeros((count.size, num_options))  # the M-step, then each piece's log-likelihood
        np.add.at(piece_ll, piece, _regressions(xv, yv, resp[piece], ridge, floor)[2])
        log_joint = piece_ll + np.log(resp.mean(0) + 1e-9)
        ll = float(np.logaddexp.reduce(log_joint, axis=1).sum())
        new = np.exp(log_joint - log_joint.max(1, keepdims=True))
        new /= new.sum(1, keepdims=True)
        converged = np.abs(new - resp).max() < 1e-6
        resp = new
        if converged:
            break
    return resp.argmax(1), ll


def linear_hmm(ds: Demonstrations, num_options: int, seed: int = 0, inits: int = LINEAR_HMM_INITS, iters: int = 60,
               ridge: float = 1e-3, stay: float = 0.95, tol: float = 1e-5, window: int = 10,
               memo: dict | None = None) -> np.ndarray:
    """int [N, T] labels in [0, num_options): the smoothed most likely option of each step
    under a switching linear regression fitted by EM, kept from the start of highest
    likelihood among `inits` k-means seeds (seed, seed + 1, ...) of each of two kinds of
    clusters: `residual_clusters` and `window_clusters`; 0 on padding. Two seeds of each were
    not enough at K = 5 with 13 demos (point mass: 0.60 and 0.78 of the mode, against 1.00
    with four; results/recovery_labels.md). `memo`, a dict kept over calls on the same demos and
    settings, holds each EM by (kind, k-means seed): 5 seeds then run 2 x 8 EMs, not 2 x 20."""
    kinds = [residual_clusters]
    pieces = int(np.ceil(np.asarray(ds.mask).sum(1) / window).sum())  # window_clusters' points (valid steps first)
    if pieces >= num_options:  # too few pieces to cluster (a handful of short demos): the global residuals only
        kinds.append(lambda d, k, s: window_clusters(d, k, s, window))
    memo, design = {} if memo is None else memo, _design(ds)
    for kind, f in enumerate(kinds):
        for i in range(inits):
            if (kind, seed + i) not in memo:
                memo[kind, seed + i] = _linear_hmm_em(design, num_options, f(ds, num_options, seed + i), iters, ridge,
                                                      stay, tol)
    return max((memo[kind, seed + i] for kind in range(len(kinds)) for i in range(inits)), key=lambda f: f[1])[0]


def window_clusters(ds: Demonstrations, num_options: int, seed: int = 0, window: int = 10) -> np.ndarray:
    """int [N, T] labels: k-means of the mean residual of each `window`-step piece under the
    *within* least-squares fit (obs and act centred in each piece). A mode that persists over
    a piece adds a constant there, which centring removes, so the slope is not biased by the
    mode the way the global fit's is where the state follows the mode (a point near its goal);
    each step gets its piece's cluster. What is constant within pieces but not a mode (a
    waypoint held for 40 steps) lands in the residual too, hence both kinds of start."""
    mask = np.asarray(ds.mask, bool)
    obs, act = np.asarray(ds.obs, np.float64)[mask], np.asarray(ds.act, np.float64)[mask]
    piece, count = _pieces(mask, window)

    def piece_mean(v):
        sums = np.zeros((count.size, v.shape[1]))
        np.add.at(sums, piece, v)
        return sums / count[:, None]

    coef, *_ = np.linalg.lstsq(obs - piece_mean(obs)[piece], act - piece_mean(act)[piece], rcond=None)
    labels = kmeans(piece_mean(act - obs @ coef), num_options, np.random.default_rng(seed))
    out = np.zeros(mask.shape, np.int32)
    out[mask] = labels[piece]
    return out


@jax.jit
def _smooth(log_init, log_trans, log_emit, mask):
    """The library's E-step with one [K, K] transition matrix for every step of every demo:
    (gamma [N, T, K], expected transition counts [K, K], log-likelihood), the counts summed
    where they are made, so that the [N, T, K, K] pairwise posteriors never reach the host."""
    def one(emit, valid):
        return inference.forward_backward(log_init, jnp.broadcast_to(log_trans, emit.shape[:1] + log_trans.shape),
                                          emit, valid)

    post = jax.vmap(one)(log_emit, mask)
    return jnp.exp(post.log_gamma), jnp.exp(post.log_xi).sum((0, 1)), post.log_likelihood.sum()


def _on_host(*arrays):
    """The arrays (float64 as float32) on the CPU backend, where `_smooth` then runs: the EM is a
    host loop of small E-steps, each a kernel launch per scan step on a GPU (ant's 15 x 1000 x 4:
    14.9 ms on an H100, 5.3 ms on its host's CPU, results/timing.md)."""
    return [jax.device_put(np.asarray(a, np.float32 if np.asarray(a).dtype == np.float64 else None),
                           jax.devices("cpu")[0]) for a in arrays]


def _design(ds):
    """(mask, x, act): the regressors [standardised obs, 1] [N, T, ds + 1] of every start's EM."""
    mask = np.asarray(ds.mask, bool)
    obs, act = np.asarray(ds.obs, np.float64), np.asarray(ds.act, np.float64)
    valid_obs = obs[mask]
    scale = np.where(valid_obs.std(0) > 0, valid_obs.std(0), 1.0)  # a conditioned design; ridge in its units
    return mask, np.concatenate([(obs - valid_obs.mean(0)) / scale, np.ones(obs.shape[:2] + (1,))], axis=-1), act


def _pieces(mask, window):
    """(piece index of every valid step [n_valid], steps per piece): each trajectory cut into
    `window`-step pieces, numbered over the valid steps in order."""
    n, t = mask.shape
    piece = (np.arange(n)[:, None] * (t // window + 1) + np.arange(t)[None, :] // window)[mask]
    _, piece, count = np.unique(piece, return_inverse=True, return_counts=True)
    return piece, count


def _var_floor(yv):
    """A deterministic action dimension keeps a finite density."""
    return 1e-6 * max(float(yv.var(0).max()), 1e-12)


def _regressions(xv, yv, gamma, ridge, floor):
    """(coef [K, D, A], var [K, A], log-density [n, K]): option j's weighted ridge least squares
    of yv on xv with weights gamma[:, j], its weighted residual variance, and log N(y; x coef,
    diag var) of every step under it. Every option's moments come from one matrix product (a
    loop over the options, K products of their own, spent most of the EM's time)."""
    (n, d), k = xv.shape, gamma.shape[1]
    moments = ((xv.T[None] * gamma.T[:, None, :]).reshape(k * d, n) @ np.concatenate([xv, yv], 1)).reshape(k, d, -1)
    total = gamma.sum(0)
    coef = np.linalg.solve(moments[..., :d] + (ridge * (total + 1.0))[:, None, None] * np.eye(d), moments[..., d:])
    sq = (yv[:, None, :] - (xv @ coef.transpose(1, 0, 2).reshape(d, -1)).reshape(n, k, -1)) ** 2  # [n, K, A]
    var = np.einsum("nk,nka->ka", gamma, sq) / np.maximum(total, 1e-9)[:, None] + floor
    return coef, var, -0.5 * (sq / var + np.log(2 * np.pi * var)).sum(-1)


def _linear_hmm_em(design, k, labels, iters, ridge, stay, tol):
    """(labels, log-likelihood) of EM for the switching linear regression from `labels`."""
    mask, x, act = design
    xv, yv = x[mask], act[mask]
    floor = _var_floor(yv)
    gamma = np.eye(k)[labels[mask]]
    # Stay with probability `stay`, switch to each other option with the rest shared; with one
    # option there is nothing to switch to, and it stays with probability 1.
    trans = np.eye(k) if k == 1 else np.full((k, k), (1 - stay) / (k - 1)) + np.eye(k) * (stay - (1 - stay) / (k - 1))
    first = np.full(k, 1.0 / k)
    best_ll, ll = -np.inf, -np.inf
    for _ in range(iters):
        log_emit = np.zeros(mask.shape + (k,))
        log_emit[mask] = _regressions(xv, yv, gamma, ridge, floor)[2]  # the M-step, and the E-step's emissions
        g, counts, ll = (np.asarray(v, np.float64) for v in _smooth(*_on_host(np.log(first), np.log(trans),
                                                                               log_emit, mask)))
        gamma, counts, ll = g[mask], counts + 1e-3, float(ll)
        trans, first = counts / counts.sum(1, keepdims=True), (g[:, 0].sum(0) + 1e-3) / (g[:, 0].sum() + 1e-3 * k)
        if ll - best_ll < tol * abs(ll):
            break
        best_ll = ll
    out = np.zeros(mask.shape, np.int32)
    out[mask] = gamma.argmax(1)
    return out, ll
