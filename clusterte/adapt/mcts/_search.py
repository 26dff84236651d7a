"""The search: UCT with double progressive widening (rules in :mod:`clusterte.adapt.mcts`).

Tree nodes alternate between :class:`_State` (a pose; its children are actions) and
:class:`_Action` (a policy tried from that pose; its children are sampled end poses).
Shapes: ``K`` policies; ``mean`` and ``var`` are the predicted robot-frame outcome moments
(K, 3).
"""

from __future__ import annotations

import math
import time

import numpy as np

from clusterte._angles import wrap_angle, wrap_angle_scalar
from clusterte.adapt.mcts._arena import Arena, compose
from clusterte.adapt.mcts._config import MCTSConfig
from clusterte.adapt.mcts._distance import distance_field

__all__ = ["greedy_action", "plan"]


class _Stream:
    """Buffered draws from the caller's Generator (refilled in chunks, so the sequence, and
    hence the plan, is a deterministic function of the Generator's state)."""

    __slots__ = (
        "rng",
        "chunk",
        "_normals",
        "_normal_pos",
        "_uniforms",
        "_uniform_pos",
        "_normal_rows",
        "_normal_row_pos",
    )

    def __init__(self, rng: np.random.Generator, chunk: int):
        self.rng = rng
        self.chunk = max(256, int(chunk))
        self._normals: list[float] = []
        self._normal_pos = 0
        self._uniforms: list[float] = []
        self._uniform_pos = 0
        self._normal_rows = np.empty((0, 3))
        self._normal_row_pos = 0

    def normal(self) -> float:
        """One standard normal draw."""
        if self._normal_pos >= len(self._normals):
            self._normals = self.rng.standard_normal(self.chunk).tolist()
            self._normal_pos = 0
        v = self._normals[self._normal_pos]
        self._normal_pos += 1
        return v

    def uniform(self) -> float:
        """One uniform draw in [0, 1)."""
        if self._uniform_pos >= len(self._uniforms):
            self._uniforms = self.rng.random(self.chunk).tolist()
            self._uniform_pos = 0
        v = self._uniforms[self._uniform_pos]
        self._uniform_pos += 1
        return v

    def normal_block(self, n: int) -> np.ndarray:
        """``n`` rows of 3 standard normal draws, shape (n, 3)."""
        if self._normal_row_pos + n > len(self._normal_rows):
            self._normal_rows = self.rng.standard_normal((max(self.chunk, n), 3))
            self._normal_row_pos = 0
        out = self._normal_rows[self._normal_row_pos : self._normal_row_pos + n]
        self._normal_row_pos += n
        return out


class _State:
    """A pose node; its children are the actions tried from it."""

    __slots__ = (
        "x",
        "y",
        "yaw",
        "n_visits",
        "n_chosen",
        "actions",
        "candidates",
        "next_candidate",
        "seen",
    )

    def __init__(self, x: float, y: float, yaw: float):
        self.x = x
        self.y = y
        self.yaw = yaw
        self.n_visits = 0  # descents through this state
        self.n_chosen = 0  # times chosen as an outcome of its parent action
        self.actions: list[_Action] = []
        self.candidates: list[int] | None = None  # ordered candidate policies (lazy)
        self.next_candidate = 0  # next candidate to add as an action child
        self.seen: set[int] | None = None  # policies already in ``candidates``


class _Action:
    """Statistics of one (state, policy) pair.  Terminal outcomes (collision / reach) are
    accounted for in expectation from all outcome draws; the non-terminal draws form the pool
    from which DPW adds continuing outcome children."""

    __slots__ = (
        "policy",
        "n_visits",
        "value_sum",
        "deterministic",
        "n_draws",
        "n_collide",
        "n_reach",
        "pending",
        "children",
    )

    def __init__(self, policy: int, deterministic: bool):
        self.policy = policy
        self.n_visits = 0
        self.value_sum = 0.0
        self.deterministic = deterministic  # zero variance: one draw / one outcome child
        self.n_draws = 0  # outcome draws
        self.n_collide = 0  # ... that collide
        self.n_reach = 0  # ... that reach the target
        self.pending: list[list[float]] = []  # unused non-terminal end poses (x, y, yaw)
        self.children: list[_State] = []  # continuing outcome children


class _Search:
    """One decision's search: the model, the target and the tree operations."""

    def __init__(self, target, mean, var, arena: Arena, cfg: MCTSConfig, rng):
        self.cfg = cfg
        self.arena = arena
        self.rng = rng
        self.target_x = float(target[0])
        self.target_y = float(target[1])
        self.reach_r2 = float(arena.target_radius) ** 2
        mean = np.asarray(mean, dtype=float)
        var = np.asarray(var, dtype=float)
        if mean.ndim != 2 or mean.shape[1] != 3 or var.shape != mean.shape:
            raise ValueError(f"mean and var must both be (K, 3), got {mean.shape}, {var.shape}")
        if mean.shape[0] < 1:
            raise ValueError("empty repertoire")
        std = np.sqrt(np.maximum(var, 0.0))
        self.K = mean.shape[0]
        self.mean = mean
        self.std = std
        self.mean_xy = np.ascontiguousarray(mean[:, :2])  # (K, 2)
        self.mean_xy_sq = np.einsum("ij,ij->i", self.mean_xy, self.mean_xy)  # (K,)
        self.mean_list = mean.tolist()
        self.std_list = std.tolist()
        self.deterministic = (std.max(axis=1) == 0.0).tolist()
        self.stream = _Stream(rng, 4096)
        self.n_batch = min(self.K, cfg.n_candidates)
        self.n_rollout_fallback = min(self.K, 32)
        self.rollout_policies = _rollout_subset(mean, std, cfg.rollout_actions)
        self.rollout_ids = self.rollout_policies.tolist()
        self.rollout_mean_xy = np.ascontiguousarray(self.mean_xy[self.rollout_policies])
        self.rollout_mean_xy_sq = self.mean_xy_sq[self.rollout_policies]
        self.field = distance_field(arena, target) if cfg.geodesic else None
        self.typical_step = max(float(np.percentile(np.sqrt(self.mean_xy_sq), 90)), 1e-3)
        self.robot_radius = float(arena.robot_radius)
        self.segment_t = np.arange(1, cfg.segment_samples + 1, dtype=float) / cfg.segment_samples

    # ---- geometry helpers ---------------------------------------------------------------
    def _scores(self, x, y, yaw, mean_xy=None, mean_xy_sq=None) -> np.ndarray:
        """Goal distance of every policy's mean end point (lower is better): obstacle-aware
        distance-to-go when the arena has obstacles, else squared Euclidean distance up to a
        constant.  ``mean_xy``/``mean_xy_sq`` select a subset (rollouts)."""
        if mean_xy is None:
            mean_xy, mean_xy_sq = self.mean_xy, self.mean_xy_sq
        c, s = math.cos(yaw), math.sin(yaw)
        if self.field is not None:
            mx, my = mean_xy[:, 0], mean_xy[:, 1]
            return self.field(x + c * mx - s * my, y + s * mx + c * my)
        ddx, ddy = self.target_x - x, self.target_y - y
        lx, ly = c * ddx + s * ddy, -s * ddx + c * ddy  # target in the robot frame
        return mean_xy_sq - mean_xy @ np.array((2.0 * lx, 2.0 * ly))

    def _mean_hits(self, x, y, yaw, a) -> bool:
        m = self.mean_list[a]
        c, s = math.cos(yaw), math.sin(yaw)
        x1 = x + c * m[0] - s * m[1]
        y1 = y + s * m[0] + c * m[1]
        return self.arena._segment_hits(x, y, x1, y1, self.cfg.segment_samples)

    def _free(self, x, y, yaw, idx: np.ndarray) -> np.ndarray:
        """Vectorised: True where the mean move of policy ``idx[i]`` from (x, y, yaw) is free."""
        c, s = math.cos(yaw), math.sin(yaw)
        m = self.mean_xy[idx]
        ex = c * m[:, 0] - s * m[:, 1]
        ey = s * m[:, 0] + c * m[:, 1]
        t = self.segment_t
        hit = self.arena._hits_xy(x + ex[:, None] * t, y + ey[:, None] * t, self.robot_radius)
        return ~hit.any(axis=1)

    def _ranked_free(self, x, y, yaw, scores, want: int, skip=None):
        """Up to ``want`` policies (not in ``skip``) with collision-free mean moves, closest
        predicted end point first, examining a geometrically growing prefix of the ranking.
        Also returns the blocked ones met on the way (in rank order)."""
        K = self.K
        n_skip = 0 if skip is None else len(skip)
        pool = min(K, n_skip + 3 * want)
        while True:
            idx = np.argpartition(scores, pool - 1)[:pool] if pool < K else np.arange(K)
            idx = idx[np.argsort(scores[idx], kind="stable")]
            if skip:
                idx = idx[[a not in skip for a in idx.tolist()]]
            ok = self._free(x, y, yaw, idx) if len(idx) else np.zeros(0, bool)
            if ok.sum() >= want or pool >= K:
                return idx[ok][:want].tolist(), idx[~ok].tolist()
            pool = min(K, 4 * pool)

    # ---- tree pieces --------------------------------------------------------------------
    def _extend_candidates(self, node: _State) -> bool:
        """Append the next goal-directed batch to ``node.candidates``: the ``n_candidates``
        unseen policies whose predicted mean end points are closest to the target among those
        whose mean move is collision-free (colliding ones only once no free one is left), with
        ``n_random`` random unseen policies interleaved.  Returns False when nothing is left."""
        cfg = self.cfg
        K = self.K
        if node.candidates is None:
            node.candidates, node.seen = [], set()
        seen = node.seen
        if len(seen) >= K:
            return False
        n = self.n_batch
        scores = self._scores(node.x, node.y, node.yaw)
        batch, blocked = self._ranked_free(node.x, node.y, node.yaw, scores, n, seen)
        if len(batch) < n:
            batch += blocked[: n - len(batch)]
        seen.update(batch)
        if cfg.n_random > 0 and len(seen) < K:
            extra = []
            for a in self.rng.integers(0, K, size=3 * cfg.n_random).tolist():
                if a not in seen:
                    seen.add(a)
                    extra.append(a)
                    if len(extra) == cfg.n_random:
                        break
            if extra and batch:
                stride = max(2, len(batch) // len(extra))
                out, i_extra = [], 0
                for i, a in enumerate(batch):
                    out.append(a)
                    if (i + 1) % stride == 0 and i_extra < len(extra):
                        out.append(extra[i_extra])
                        i_extra += 1
                out.extend(extra[i_extra:])
                batch = out
            else:
                batch = batch + extra
        node.candidates.extend(batch)
        return bool(batch)

    def _draw(self, node: _State, act: _Action) -> None:
        """Draw a batch of outcomes of ``act`` from ``node`` (vectorised): count collisions and
        reaches, keep non-terminal end poses in the pool."""
        a = act.policy
        n_draws = 1 if act.deterministic else self.cfg.outcome_samples
        # (n_draws, 3) robot-frame moves
        moves = self.mean[a] + self.std[a] * self.stream.normal_block(n_draws)
        x, y, yaw = node.x, node.y, node.yaw
        c, s = math.cos(yaw), math.sin(yaw)
        ex = c * moves[:, 0] - s * moves[:, 1]
        ey = s * moves[:, 0] + c * moves[:, 1]
        t = self.segment_t
        hit = self.arena._hits_xy(x + ex[:, None] * t, y + ey[:, None] * t, self.robot_radius)
        hit = hit.any(axis=1)
        ex += x
        ey += y
        reach = ((ex - self.target_x) ** 2 + (ey - self.target_y) ** 2 <= self.reach_r2) & ~hit
        cont = ~(hit | reach)
        act.n_draws += n_draws
        n_collide = int(hit.sum())
        n_reach = int(reach.sum())
        act.n_collide += n_collide
        act.n_reach += n_reach
        if n_collide + n_reach < n_draws:
            th = wrap_angle(yaw + moves[cont, 2])
            act.pending.extend(np.stack((ex[cont], ey[cont], th), axis=1).tolist())

    def _step_mean(self, x, y, yaw, a):
        """Deterministic (mean) outcome of policy ``a``: new pose, reward, terminal."""
        m = self.mean_list[a]
        ddx, ddy, dth = m
        if self.cfg.rollout_noise and not self.deterministic[a]:
            sd = self.std_list[a]
            stream = self.stream
            ddx += sd[0] * stream.normal()
            ddy += sd[1] * stream.normal()
            dth += sd[2] * stream.normal()
        c, s = math.cos(yaw), math.sin(yaw)
        x1 = x + c * ddx - s * ddy
        y1 = y + s * ddx + c * ddy
        yaw1 = wrap_angle_scalar(yaw + dth)
        cfg = self.cfg
        if self.arena._segment_hits(x, y, x1, y1, cfg.segment_samples):
            return x1, y1, yaw1, cfg.penalty_collision, True
        ex, ey = x1 - self.target_x, y1 - self.target_y
        if ex * ex + ey * ey <= self.reach_r2:
            return x1, y1, yaw1, cfg.reward_reach, True
        return x1, y1, yaw1, -cfg.step_cost, False

    def _rollout_action(self, x, y, yaw) -> int | None:
        """Goal-directed default policy: the policy whose mean end point is closest to the
        target among collision-free mean moves (epsilon: a random free policy instead)."""
        stream = self.stream
        K = self.K
        if self.cfg.rollout_epsilon > 0.0 and stream.uniform() < self.cfg.rollout_epsilon:
            a = min(int(stream.uniform() * K), K - 1)
            if not self._mean_hits(x, y, yaw, a):
                return a
        ids = self.rollout_ids
        scores = self._scores(x, y, yaw, self.rollout_mean_xy, self.rollout_mean_xy_sq)
        j = int(np.argmin(scores))
        if not self._mean_hits(x, y, yaw, ids[j]):
            return ids[j]
        m = min(self.n_rollout_fallback, len(scores))
        idx = np.argpartition(scores, m - 1)[:m] if m < len(scores) else np.arange(len(scores))
        idx = self.rollout_policies[idx[np.argsort(scores[idx])]]
        ok = self._free(x, y, yaw, idx)
        if ok.any():
            return int(idx[int(np.argmax(ok))])
        return None

    def _rollout(self, x, y, yaw, steps: int) -> float:
        cfg = self.cfg
        g = cfg.gamma
        ret, disc = 0.0, 1.0
        for _ in range(steps):
            a = self._rollout_action(x, y, yaw)
            if a is None:  # no goal-directed free mean move: stop, value by the heuristic
                break
            x, y, yaw, r, term = self._step_mean(x, y, yaw, a)
            ret += disc * r
            if term:
                return ret
            disc *= g
        return ret + disc * self._leaf_value(x, y)

    def _leaf_value(self, x, y) -> float:
        """Optimistic value of an unexpanded pose: the discounted return of walking straight
        to the target in steps of a typical long move (``leaf_heuristic``; else 0)."""
        cfg = self.cfg
        if not cfg.leaf_heuristic:
            return 0.0
        if self.field is not None:
            d = self.field.at(x, y) - self.arena.target_radius
        else:
            d = math.hypot(x - self.target_x, y - self.target_y) - self.arena.target_radius
        n = max(1, math.ceil(d / self.typical_step))
        g = cfg.gamma ** (n - 1)
        run = (n - 1) if cfg.gamma == 1.0 else (1.0 - g) / (1.0 - cfg.gamma)
        return g * cfg.reward_reach - cfg.step_cost * run

    def simulate(self, node: _State, depth: int) -> float:
        """One UCT descent from the non-terminal ``node`` at ``depth``; returns the (partly
        expected) discounted return from ``node`` onward."""
        cfg = self.cfg
        if depth >= cfg.max_depth:
            return self._leaf_value(node.x, node.y)
        node.n_visits += 1
        # progressive widening over actions
        limit = math.ceil(cfg.pw_action_k * node.n_visits**cfg.pw_action_alpha)
        if len(node.actions) < limit and (
            (node.candidates is not None and node.next_candidate < len(node.candidates))
            or self._extend_candidates(node)
        ):
            a = node.candidates[node.next_candidate]
            node.next_candidate += 1
            node.actions.append(_Action(a, self.deterministic[a]))
        # UCT selection (untried actions first)
        act, best_u = None, -math.inf
        log_n = math.log(node.n_visits)
        c = cfg.c_uct
        for b in node.actions:
            if b.n_visits == 0:
                act = b
                break
            u = b.value_sum / b.n_visits + c * math.sqrt(log_n / b.n_visits)
            if u > best_u:
                act, best_u = b, u
        if act.n_draws == 0:
            self._draw(node, act)
        # terminal outcomes in expectation, continuing ones through DPW
        n_continue = act.n_draws - act.n_collide - act.n_reach
        terminal_value = (
            act.n_collide * cfg.penalty_collision + act.n_reach * cfg.reward_reach
        ) / act.n_draws
        if n_continue == 0:
            v = terminal_value
        else:
            outcome_limit = (
                1
                if act.deterministic
                else math.ceil(cfg.pw_outcome_k * (act.n_visits + 1) ** cfg.pw_outcome_alpha)
            )
            if len(act.children) < outcome_limit and not act.pending:
                self._draw(node, act)  # more draws (also refines the terminal estimates)
                n_continue = act.n_draws - act.n_collide - act.n_reach
                terminal_value = (
                    act.n_collide * cfg.penalty_collision + act.n_reach * cfg.reward_reach
                ) / act.n_draws
            if len(act.children) < outcome_limit and act.pending:
                x1, y1, yaw1 = act.pending.pop()
                child = _State(x1, y1, yaw1)
                child.n_chosen = 1
                child.n_visits = 1  # the rollout is the child's first visit
                act.children.append(child)
                child_value = self._rollout(x1, y1, yaw1, cfg.max_depth - depth - 1)
            else:
                # revisit the least-chosen outcome: children are i.i.d. draws, so balanced
                # visits keep Q an average over them (visit-proportional revisiting is a Polya
                # urn whose shares do not converge to the sample frequencies)
                children = act.children
                child = children[0]
                if len(children) > 1:
                    fewest = child.n_chosen
                    for o in children:
                        if o.n_chosen < fewest:
                            child, fewest = o, o.n_chosen
                child.n_chosen += 1
                child_value = self.simulate(child, depth + 1)
            v = terminal_value + (n_continue / act.n_draws) * (
                cfg.gamma * child_value - cfg.step_cost
            )
        act.n_visits += 1
        act.value_sum += v
        return v


def _rollout_subset(mean: np.ndarray, std: np.ndarray, n: int) -> np.ndarray:
    """Policies used by the rollout policy: one representative (lowest total std) per cell of
    a grid over predicted (dx, dy) sized so the disc of moves holds about ``n`` cells."""
    n_pol = mean.shape[0]
    if n_pol <= n:
        return np.arange(n_pol)
    xy = mean[:, :2]
    R = float(np.percentile(np.hypot(xy[:, 0], xy[:, 1]), 95))
    b = max(R * math.sqrt(math.pi / n), 1e-6)
    q = np.floor(xy / b).astype(np.int64)
    keys = (q[:, 0] - q[:, 0].min()) * (int(q[:, 1].max() - q[:, 1].min()) + 1) + (
        q[:, 1] - q[:, 1].min()
    )
    order = np.lexsort((std.sum(axis=1), keys))
    _, first = np.unique(keys[order], return_index=True)
    return np.sort(order[first])


def _root_choice(root: _State) -> int:
    best = max(
        root.actions,
        key=lambda a: (a.n_visits, a.value_sum / a.n_visits if a.n_visits else -math.inf),
    )
    return int(best.policy)


def plan(
    pose,
    target,
    mean,
    var,
    arena: Arena,
    cfg: MCTSConfig | None = None,
    rng: np.random.Generator | None = None,
    return_stats: bool = False,
):
    """Choose the repertoire policy to execute next.

    Parameters
    ----------
    pose : array-like of shape (3,)
        World pose ``(x, y, yaw)``.
    target : array-like of shape (2,)
    mean : array-like of shape (K, 3)
        Predicted robot-frame outcome ``(dx, dy, dyaw)`` of each policy.
    var : array-like of shape (K, 3)
        Its variance (independent Gaussian per dimension).
    arena : Arena
    cfg : MCTSConfig, optional
        Default settings if None.
    rng : numpy.random.Generator
        Required; the only source of randomness (its state advances).
    return_stats : bool, default=False

    Returns
    -------
    action : int
        The most-visited root action (ties broken by mean value), a policy id in [0, K).
    stats : dict
        Only if ``return_stats``: ``iterations``, ``seconds``, and per root action (in the
        order added) ``root_actions``, ``root_visits``, ``root_values``.
    """
    cfg = MCTSConfig() if cfg is None else cfg
    if rng is None:
        raise ValueError("plan() needs an explicit numpy Generator (rng=np.random.default_rng(s))")
    t0 = time.perf_counter()
    search = _Search(target, mean, var, arena, cfg, rng)
    root = _State(float(pose[0]), float(pose[1]), float(pose[2]))
    deadline = None if cfg.time_budget_s is None else t0 + cfg.time_budget_s
    it = 0
    for it in range(1, cfg.iterations + 1):  # noqa: B007
        search.simulate(root, 0)
        if deadline is not None and time.perf_counter() > deadline:
            break
    a = _root_choice(root)
    if not return_stats:
        return a
    stats = {
        "iterations": it,
        "seconds": time.perf_counter() - t0,
        "root_actions": [x.policy for x in root.actions],
        "root_visits": [x.n_visits for x in root.actions],
        "root_values": [
            x.value_sum / x.n_visits if x.n_visits else float("nan") for x in root.actions
        ],
    }
    return a, stats


def greedy_action(pose, target, mean, arena: Arena, segment_samples: int = 4) -> int:
    """One-step baseline: the policy whose predicted mean end point is closest to ``target``
    among those whose mean move does not collide (closest overall if all collide).

    Parameters
    ----------
    pose : array-like of shape (3,)
    target : array-like of shape (2,)
    mean : array-like of shape (K, 3)
    arena : Arena
    segment_samples : int, default=4

    Returns
    -------
    int
        A policy id in [0, K).
    """
    mean = np.asarray(mean, dtype=float)
    ends = compose(np.asarray(pose, dtype=float), mean)
    d2 = np.sum((ends[:, :2] - np.asarray(target, dtype=float)[:2]) ** 2, axis=1)
    hits = arena.segment_collides(
        np.asarray(pose, dtype=float)[:2], ends[:, :2], n_samples=segment_samples
    )
    if np.all(hits):
        return int(np.argmin(d2))
    return int(np.argmin(np.where(hits, np.inf, d2)))
