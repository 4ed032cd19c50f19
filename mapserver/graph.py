"""The fleet's pose graph: per-robot odometry chains, intra- and inter-robot loops, robots
starting in unknown frames, optimised with gtsam (iSAM2 + GNC-TLS).

    g = FleetGraph()
    g.add_keyframe("a", 0, odom_pose, odom_cov)        # first robot: its odometry frame = map frame
    g.add_keyframe("a", 1, odom_pose, odom_cov)        # between factor from the odometry difference
    g.add_loop("a", 1, "b", 0, T_a_b, information)     # a-from-b, e.g. LoopResult.T_a_b
    g.optimize()
    g.merged(); g.map_from_odom(); g.keyframe_poses()

How iSAM2 and GNC work together (``GraphConfig.robust = "gnc"``, the default)
    * iSAM2 carries every update: new keyframes (between factors, initialised by chaining the
      odometry onto the current estimate) and new loops that stay inside a component. Loops
      that no GNC run has judged yet go in *provisionally*, behind a Cauchy kernel, so a
      false one cannot wreck the published map before it is judged (APIS.md §5: iSAM2 +
      Cauchy mostly rejects outliers).
    * A GNC-TLS batch re-solve (``GncLMOptimizer``, odometry and priors as known inliers)
      judges *all* loops, old and new, whenever (a) new loops would connect two components
      (a merge: the newcomer's poses must be re-initialised in the map frame anyway, which
      iSAM2 cannot do in place), (b) the loops added since the last run reach
      ``max(gnc_min_new_loops, gnc_new_loop_fraction * loops at the last run)`` (a geometric
      schedule: O(log n) runs, while the first loops -- the ones that merge robots and
      shape the map -- are judged at once), or (c) the caller asks (``optimize(full=True)``,
      e.g. before an export). Its outlier decisions (TLS weight < ``inlier_weight``) are kept
      until the next run; iSAM2 is then rebuilt from the GNC solution with the inliers as
      plain Gaussian factors, so after every re-solve the estimate *is* the GNC-TLS optimum,
      which APIS.md §5 measured equal to the outlier-free oracle (5/5 outliers rejected,
      where iSAM2 + Cauchy left 0.4 m of extra error).
    A re-solve first tries plain least squares over the loops not rejected before (one LM
    solve): if every one of them then sits under the TLS inlier threshold and every rejected
    one above it, those decisions are a TLS fixed point and GNC is skipped. If only loops
    never judged before break that, the ones over the threshold are dropped and the check
    is repeated once; only when neither passes does GNC run (dozens of LM solves). Why not GNC on every loop: each run
    costs seconds at thousands of poses; the schedule keeps the number of runs logarithmic. Why not Cauchy alone: an
    M-estimator needs a good initial estimate, and a true loop closing metres of drift
    looks like an outlier to it; GNC starts from the convex surrogate.

Unknown start frames
    The first robot added defines the map frame. Robots are grouped into components by their
    (non-rejected) inter-robot loops; each component is anchored by one tight prior on the
    first keyframe of its earliest robot, at that keyframe's odometry pose, so the map
    component lives in the first robot's odometry frame and every other component in its
    own root's odometry frame (solvable on its own, reported per robot in its own odometry
    frame). A merge re-initialises the joining robots by the transform their connecting
    loops imply (the one most other connecting loops agree with, so one false loop among
    several does not decide it), then the GNC re-solve runs. During that run every non-root
    robot also carries a negligible prior on its first pose, so the problem stays
    well-posed if GNC rejects the only loop holding a robot in; it is then split off again.

Determinism
    Nothing depends on time or threads: the same calls in the same order (``optimize``
    included: its points decide when iSAM2 updates and GNC runs) give the same poses (to the
    bit, in the tests), which is what the server's ``--resume`` relies on when it replays its
    log. ``optimize(full=True)`` ends in the GNC-TLS optimum of all factors, so two runs that
    optimised at different points agree after it to ~1e-8 m (tested to 1e-6): call it before
    exports and reports.

Prior maps (``GraphConfig.map_frame = "anchors"``)
    The map frame is an external map's: no robot defines it. ``add_map_anchor`` puts a prior
    factor (map-from-keyframe) on one keyframe; every anchored robot joins one virtual map
    node in the component union-find, and that component (anchors, plus robots joined to them
    by loops) is the map component: it carries no root prior, the anchors hold it, and a new
    anchor forces a batch re-solve that moves the joining group into the map frame by its
    first anchor (as a merge does by loops). Anchors are known inliers for GNC. Robots of
    other components stay unmerged, in their own odometry frames.

``map_from_odom`` is the correction at each robot's latest keyframe
(``pose_map(last) @ inv(odom(last))``), the transform a robot applies to its current
odometry pose to place itself in the map; identity while unmerged.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

__all__ = ["GraphConfig", "FleetGraph", "LoopStatus"]

log = logging.getLogger(__name__)

RobustMode = Literal["gnc", "cauchy", "none"]
LoopStatus = Literal["pending", "provisional", "inlier", "outlier"]

_RIGID_TOL = 1e-4   # max |R^T R - I| accepted for an input rotation (then re-orthonormalised)


@dataclass(frozen=True)
class GraphConfig:
    # Anchor of each component (tight prior on its root's first keyframe), sigmas [rot rad, trans m].
    anchor_sigmas: tuple[float, float] = (1e-6, 1e-6)
    # Prior on every non-root robot's first pose during a GNC run only (keeps it well-posed).
    gnc_weak_prior_sigmas: tuple[float, float] = (math.pi, 1e3)
    # Added to every loop covariance (rad, m): GICP's information is millimetre-tight on clean
    # scans, far tighter than the odometry it is checked against; without a floor a small
    # odometry-covariance mismatch turns true loops into many-sigma "outliers" for GNC.
    loop_extra_sigmas: tuple[float, float] = (0.003, 0.03)
    min_sigma: float = 1e-6                 # eigenvalue floor (sqrt) of every covariance
    robust: RobustMode = "gnc"              # "cauchy": iSAM2 + Cauchy only; "none": Gaussian loops
    cauchy_k: float = 1.0                   # kernel width for provisional / "cauchy" loops, in sigmas
    gnc_loss: Literal["TLS", "GM"] = "TLS"
    gnc_inlier_probability: float = 0.99    # chi^2(6) quantile of the TLS inlier threshold
    inlier_weight: float = 0.5              # GNC weight below this: the loop is rejected
    gnc_min_new_loops: int = 1
    gnc_new_loop_fraction: float = 0.25
    relinearize_threshold: float = 0.01
    relinearize_skip: int = 1
    extra_isam2_updates: int = 2            # more iSAM2 iterations after an update that adds loops
    lm_max_iterations: int = 30             # LM inside the batch re-solve (per GNC step)
    fast_path: bool = True                  # least-squares fixed-point checks before GNC proper
    lm_relative_error_tol: float = 1e-5
    # "first_robot": the first robot's odometry frame is the map frame (the fleet contract);
    # "anchors": an external map's frame (a prior map) -- robots are placed in it by map
    # anchors (add_map_anchor) or by loops to anchored robots, and are unmerged until then.
    map_frame: Literal["first_robot", "anchors"] = "first_robot"

    def __post_init__(self) -> None:
        if self.robust not in ("gnc", "cauchy", "none"):
            raise ValueError(f"unknown robust mode {self.robust!r}; choose gnc, cauchy or none")
        if self.gnc_loss not in ("TLS", "GM"):
            raise ValueError(f"unknown gnc_loss {self.gnc_loss!r}; choose TLS or GM")
        if not 0.0 < self.gnc_inlier_probability < 1.0 or not 0.0 < self.inlier_weight < 1.0:
            raise ValueError("gnc_inlier_probability and inlier_weight must lie in (0, 1)")
        sig = (*self.anchor_sigmas, *self.gnc_weak_prior_sigmas, self.min_sigma, self.cauchy_k)
        if not all(s > 0 for s in sig) or min(self.loop_extra_sigmas) < 0:
            raise ValueError("sigmas and cauchy_k must be > 0 (loop_extra_sigmas >= 0)")
        if self.map_frame not in ("first_robot", "anchors"):
            raise ValueError(f"unknown map_frame {self.map_frame!r}; choose first_robot or anchors")
        if self.gnc_min_new_loops < 1 or self.gnc_new_loop_fraction < 0 or self.extra_isam2_updates < 0:
            raise ValueError("gnc_min_new_loops >= 1, gnc_new_loop_fraction >= 0, extra_isam2_updates >= 0")


@dataclass
class _Loop:
    robot_a: str
    seq_a: int
    robot_b: str
    seq_b: int
    T: np.ndarray                 # a-from-b
    cov: np.ndarray               # (6, 6) with the extra sigmas added
    status: LoopStatus = "pending"
    weight: float = 1.0


@dataclass
class _Anchor:
    robot: str
    seq: int
    T: np.ndarray                 # map-from-keyframe
    cov: np.ndarray               # (6, 6) [rot, trans]


#: The frame name of the component that holds the map anchors (no robot may be called this:
#: robot ids are [A-Za-z0-9_-]).
MAP_FRAME = "<map>"


@dataclass
class _Robot:
    index: int
    odom: list[np.ndarray] = field(default_factory=list)        # odom-from-keyframe
    rel_cov: list[np.ndarray] = field(default_factory=list)     # [i]: covariance of motion i-1 -> i
    estimated: int = 0            # keyframes inside iSAM2
    frame: str = ""               # root robot whose frame this robot's estimate is in


# ---- small numeric helpers -------------------------------------------------------------------

def _rigid(T: object, what: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{what} must be a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > _RIGID_TOL or np.linalg.det(R) <= 0 \
            or np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise ValueError(f"{what} is not a rigid transform")
    U, _, Vt = np.linalg.svd(R)
    out = T.copy()
    out[:3, :3] = U @ Vt
    out[3] = (0, 0, 0, 1)
    return out


def _spd(M: object, what: str, floor: float) -> np.ndarray:
    M = np.asarray(M, dtype=np.float64)
    if M.shape != (6, 6) or not np.all(np.isfinite(M)):
        raise ValueError(f"{what} must be a finite 6x6 matrix, got shape {M.shape}")
    if np.abs(M - M.T).max() > 1e-6 * max(np.abs(M).max(), 1e-300):
        raise ValueError(f"{what} is not symmetric")
    M = 0.5 * (M + M.T)
    lam, V = np.linalg.eigh(M)
    # the protocol's tolerance (limits.PSD_RTOL): anything a valid message carries is accepted;
    # a zero matrix (allowed on the wire) becomes the floor
    if lam.min() < -1e-6 * np.abs(lam).max():
        raise ValueError(f"{what} is not positive semi-definite")
    return (V * np.maximum(lam, floor)) @ V.T


def _inv_rigid(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _diag_cov(sigmas: tuple[float, float]) -> np.ndarray:
    r, t = sigmas
    return np.diag([r * r] * 3 + [t * t] * 3)


def _close(A: np.ndarray, B: np.ndarray, at: np.ndarray, tol_m: float = 2.0, tol_deg: float = 5.0) -> bool:
    """Do two frame transforms place pose ``at`` within tol of each other?"""
    D = _inv_rigid(A @ at) @ (B @ at)
    ang = math.degrees(math.acos(float(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1))))
    return float(np.linalg.norm(D[:3, 3])) <= tol_m and ang <= tol_deg


def _chi2_quantile(p: float, dof: int) -> float:
    """Quantile of chi^2 with an even number of degrees of freedom (closed-form CDF,
    bisection): importing scipy.stats for this costs ~1 s on the first optimize."""
    if dof % 2:
        raise ValueError("only even degrees of freedom")

    def cdf(x: float) -> float:
        h, term, total = x / 2.0, 1.0, 1.0
        for k in range(1, dof // 2):
            term *= h / k
            total += term
        return 1.0 - math.exp(-h) * total

    lo, hi = 0.0, 1.0
    while cdf(hi) < p:
        hi *= 2.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if cdf(mid) < p else (lo, mid)
    return 0.5 * (lo + hi)


class _UnionFind:
    def __init__(self, n: int) -> None:
        self.parent = list(range(n))

    def find(self, i: int) -> int:
        while self.parent[i] != i:
            self.parent[i] = self.parent[self.parent[i]]
            i = self.parent[i]
        return i

    def union(self, i: int, j: int) -> None:
        a, b = self.find(i), self.find(j)
        if a != b:  # the smaller index (earlier robot) stays the root
            self.parent[max(a, b)] = min(a, b)


# ---- the graph -------------------------------------------------------------------------------

class FleetGraph:
    """Pose graph of the whole fleet (see the module docstring). Not thread-safe."""

    def __init__(self, config: GraphConfig | None = None) -> None:
        import gtsam  # noqa: F401  (fail early with a clear ImportError)

        self.config = config or GraphConfig()
        self._robots: dict[str, _Robot] = {}
        self._loops: list[_Loop] = []
        self._anchors: list[_Anchor] = []
        self._anchors_pending = False               # anchors added since the last optimize
        self._isam = None
        self._estimate = None                       # gtsam.Values of the last optimize
        self._poses: dict[str, np.ndarray] = {}    # robot -> (estimated, 4, 4) in its `frame`
        self._loops_at_last_gnc = 0
        self._gnc_pending = 0                       # loops added since the last GNC run
        self.gnc_runs = 0                           # batch re-solves that judged the loops
        self.gnc_full_runs = 0                      # ... of which needed GNC proper (no fast path)

    # ---- input ---------------------------------------------------------------------------

    @property
    def robots(self) -> list[str]:
        return list(self._robots)

    def num_keyframes(self, robot: str) -> int:
        r = self._robots.get(robot)
        return 0 if r is None else len(r.odom)

    def add_keyframe(self, robot: str, seq: int, odom_pose: np.ndarray, odom_cov: np.ndarray) -> None:
        """Append keyframe ``seq`` (the robot's next) with its odometry pose; ValueError on a gap,
        a duplicate or malformed matrices (nothing is changed then)."""
        if not isinstance(robot, str) or not robot:
            raise ValueError(f"robot must be a non-empty str, got {robot!r}")
        r = self._robots.get(robot)
        expected = 0 if r is None else len(r.odom)
        if isinstance(seq, bool) or not isinstance(seq, (int, np.integer)) or int(seq) != expected:
            raise ValueError(f"robot {robot!r}: keyframe seq {seq!r} is not the next one ({expected})")
        pose = _rigid(odom_pose, "odom_pose")
        cov = _spd(odom_cov, "odom_cov", self.config.min_sigma ** 2)
        if r is None:
            r = self._robots[robot] = _Robot(len(self._robots), frame=robot)
        r.odom.append(pose)
        r.rel_cov.append(cov)

    def add_loop(self, robot_a: str, seq_a: int, robot_b: str, seq_b: int, T_a_b: np.ndarray,
                 information: np.ndarray) -> None:
        """Add a loop factor: ``T_a_b`` maps keyframe b's points into keyframe a's frame;
        ``information`` its 6x6 information ([rot, trans], right perturbation)."""
        for rb, s in ((robot_a, seq_a), (robot_b, seq_b)):
            if rb not in self._robots or isinstance(s, bool) or not isinstance(s, (int, np.integer)) \
                    or not 0 <= int(s) < len(self._robots[rb].odom):
                raise ValueError(f"loop endpoint ({rb!r}, {s!r}) is not a keyframe of this graph")
        if robot_a == robot_b and int(seq_a) == int(seq_b):
            raise ValueError("a loop must join two different keyframes")
        T = _rigid(T_a_b, "T_a_b")
        info = _spd(information, "information", 0.0)
        if np.linalg.eigvalsh(info).min() <= 0:
            raise ValueError("information must be positive definite")
        cov = np.linalg.inv(info) + _diag_cov(self.config.loop_extra_sigmas)
        cov = _spd(0.5 * (cov + cov.T), "loop covariance", self.config.min_sigma ** 2)
        self._loops.append(_Loop(robot_a, int(seq_a), robot_b, int(seq_b), T, cov))
        self._gnc_pending += 1

    def add_map_anchor(self, robot: str, seq: int, map_from_keyframe: np.ndarray, information: np.ndarray) -> None:
        """Place keyframe ``seq`` of ``robot`` in the external map's frame (a prior-map
        localisation): a prior factor ``map_from_keyframe`` with ``information`` ([rot,
        trans]). Only with ``GraphConfig.map_frame == "anchors"``. Anchors are trusted (known
        inliers for GNC): accept only verified localisations. The robot's component (and
        everything loops join to it) moves into the map frame at the next optimize."""
        if self.config.map_frame != "anchors":
            raise ValueError("map anchors need GraphConfig(map_frame='anchors') (a prior map defines the frame)")
        r = self._robots.get(robot)
        if r is None or isinstance(seq, bool) or not isinstance(seq, (int, np.integer)) \
                or not 0 <= int(seq) < len(r.odom):
            raise ValueError(f"anchor ({robot!r}, {seq!r}) is not a keyframe of this graph")
        T = _rigid(map_from_keyframe, "map_from_keyframe")
        info = _spd(information, "information", 0.0)
        if np.linalg.eigvalsh(info).min() <= 0:
            raise ValueError("information must be positive definite")
        cov = _spd(np.linalg.inv(info), "anchor covariance", self.config.min_sigma ** 2)
        self._anchors.append(_Anchor(robot, int(seq), T, cov))
        self._anchors_pending = True

    @property
    def anchors(self) -> list[tuple[str, int]]:
        """(robot, seq) of every map anchor, in the order added."""
        return [(a.robot, a.seq) for a in self._anchors]

    # ---- output --------------------------------------------------------------------------

    def merged(self) -> dict[str, bool]:
        """Robot -> whether it is in the map frame's component (as of the last optimize)."""
        if self.config.map_frame == "anchors":
            return {name: r.frame == MAP_FRAME for name, r in self._robots.items()}
        first = next(iter(self._robots), None)
        return {name: r.frame == first for name, r in self._robots.items()}

    def _poses_in_frame(self, name: str) -> np.ndarray:
        """(n, 4, 4) every keyframe of a robot in its component's frame: the estimate, then
        keyframes added since the last optimize chained on by odometry."""
        r = self._robots[name]
        est = self._poses.get(name, np.zeros((0, 4, 4)))
        n = len(r.odom)
        if len(est) == n:
            return est
        out = np.empty((n, 4, 4))
        out[: len(est)] = est
        for i in range(len(est), n):
            out[i] = r.odom[0] if i == 0 else out[i - 1] @ _inv_rigid(r.odom[i - 1]) @ r.odom[i]
        return out

    def _own_frame_correction(self, name: str, poses: np.ndarray) -> np.ndarray:
        """Transform taking an unmerged robot's poses from its component frame to its odometry frame."""
        return self._robots[name].odom[0] @ _inv_rigid(poses[0])

    def keyframe_poses(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Robot -> (seqs (M,), poses (M, 4, 4)): map-from-keyframe for merged robots, the
        robot's own odometry frame for unmerged ones."""
        merged = self.merged()
        out = {}
        for name in self._robots:
            P = self._poses_in_frame(name)
            P = self._own_frame_correction(name, P) @ P if not merged[name] else P.copy()
            out[name] = (np.arange(len(P), dtype=np.int64), P)
        return out

    def map_from_odom(self) -> dict[str, np.ndarray]:
        """Robot -> 4x4 map-from-odometry at its latest keyframe (identity while unmerged)."""
        merged = self.merged()
        out = {}
        for name, r in self._robots.items():
            if merged[name]:
                P = self._poses_in_frame(name)
                out[name] = P[-1] @ _inv_rigid(r.odom[-1])
            else:
                out[name] = np.eye(4)
        return out

    def loop_weights(self) -> list[tuple[str, int, str, int, float]]:
        """(robot_a, seq_a, robot_b, seq_b, weight) per loop in the order added: the GNC weight
        of judged loops (0 = rejected), 1 for loops not judged (yet)."""
        return [(lp.robot_a, lp.seq_a, lp.robot_b, lp.seq_b, float(lp.weight)) for lp in self._loops]

    def loop_status(self) -> list[LoopStatus]:
        """Per loop: pending (not optimised yet), provisional (in iSAM2, not judged by GNC),
        inlier, outlier."""
        return [lp.status for lp in self._loops]

    # ---- optimisation --------------------------------------------------------------------

    def optimize(self, full: bool = False) -> None:
        """Bring the estimate up to date: an incremental iSAM2 step, or a GNC re-solve when the
        schedule (module docstring), a merge, or ``full`` asks for one."""
        new_kf = any(r.estimated < len(r.odom) for r in self._robots.values())
        new_loops = [lp for lp in self._loops if lp.status == "pending"]
        if not (new_kf or new_loops or full or self._anchors_pending):
            return
        if self._isam is None or full or self._anchors_pending or self._merges(new_loops) or self._gnc_due():
            self._resolve(judge=self.config.robust == "gnc")
        else:
            self._incremental(new_loops)

    def _gnc_due(self) -> bool:
        if self.config.robust != "gnc" or self._gnc_pending == 0:
            return False
        need = max(self.config.gnc_min_new_loops,
                   math.ceil(self.config.gnc_new_loop_fraction * self._loops_at_last_gnc))
        return self._gnc_pending >= need

    def _components(self, loops: list[_Loop]) -> dict[str, str]:
        """Robot -> root robot (the earliest) of its component over the given loops, or
        MAP_FRAME for the component that holds map anchors (one component: the map joins them)."""
        names = list(self._robots)
        uf = _UnionFind(len(names) + 1)
        for lp in loops:
            uf.union(self._robots[lp.robot_a].index, self._robots[lp.robot_b].index)
        map_node = len(names)
        for a in self._anchors:
            uf.union(self._robots[a.robot].index, map_node)
        return {n: MAP_FRAME if self._anchors and uf.find(i) == uf.find(map_node) else names[uf.find(i)]
                for i, n in enumerate(names)}

    def _anchor_factor(self, a: _Anchor):
        import gtsam

        r = self._robots[a.robot]
        return gtsam.PriorFactorPose3(self._key(r, a.seq), gtsam.Pose3(a.T),
                                      gtsam.noiseModel.Gaussian.Covariance(a.cov))

    def _merges(self, new_loops: list[_Loop]) -> bool:
        active = [lp for lp in self._loops if lp.status in ("provisional", "inlier")] + new_loops
        comp = self._components(active)
        return any(comp[n] != r.frame for n, r in self._robots.items())

    @staticmethod
    def _key(r: _Robot, seq: int) -> int:
        return (r.index + 1) << 32 | seq

    def _odometry_factor(self, r: _Robot, i: int):
        import gtsam

        rel = _inv_rigid(r.odom[i - 1]) @ r.odom[i]
        return gtsam.BetweenFactorPose3(self._key(r, i - 1), self._key(r, i), gtsam.Pose3(rel),
                                        gtsam.noiseModel.Gaussian.Covariance(r.rel_cov[i]))

    def _loop_factor(self, lp: _Loop, kernel: bool):
        import gtsam

        nm = gtsam.noiseModel.Gaussian.Covariance(lp.cov)
        if kernel:
            nm = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(self.config.cauchy_k), nm)
        ra, rb = self._robots[lp.robot_a], self._robots[lp.robot_b]
        return gtsam.BetweenFactorPose3(self._key(ra, lp.seq_a), self._key(rb, lp.seq_b), gtsam.Pose3(lp.T), nm)

    def _prior(self, r: _Robot, pose: np.ndarray, sigmas: tuple[float, float]):
        import gtsam

        return gtsam.PriorFactorPose3(self._key(r, 0), gtsam.Pose3(pose),
                                      gtsam.noiseModel.Gaussian.Covariance(_diag_cov(sigmas)))

    def _kernel_for(self, lp: _Loop) -> bool:
        """Whether a loop goes into iSAM2 behind the Cauchy kernel."""
        mode = self.config.robust
        return mode == "cauchy" or (mode == "gnc" and lp.status != "inlier")

    def _incremental(self, new_loops: list[_Loop]) -> None:
        import gtsam

        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        for name, r in self._robots.items():
            if r.estimated == len(r.odom):
                continue
            P = self._poses_in_frame(name)
            for i in range(r.estimated, len(r.odom)):
                if i == 0:  # a new robot: its own component, anchored in its own odometry frame
                    graph.add(self._prior(r, r.odom[0], self.config.anchor_sigmas))
                    r.frame = name
                else:
                    graph.add(self._odometry_factor(r, i))
                values.insert(self._key(r, i), gtsam.Pose3(P[i]))
            r.estimated = len(r.odom)
        for lp in new_loops:
            lp.status = "provisional" if self.config.robust == "gnc" else "inlier"
            graph.add(self._loop_factor(lp, self._kernel_for(lp)))
        self._isam.update(graph, values)
        for _ in range(self.config.extra_isam2_updates if new_loops else 0):
            self._isam.update()
        self._read_estimate(self._isam.calculateEstimate())

    def _read_estimate(self, est) -> None:
        """All keyframe poses out of a gtsam.Values in one call (extractPose3: rows in key
        order, which is robot then seq, see _key): reading them one by one cost more than the
        iSAM2 step itself once the fleet's graph held thousands of keyframes."""
        import gtsam

        self._estimate = est
        keys = np.asarray(est.keys(), dtype=np.uint64)
        rows = gtsam.utilities.extractPose3(est)
        if len(rows) != len(keys):   # other value types in the estimate: read pose by pose
            self._poses = {name: np.stack([est.atPose3(self._key(r, i)).matrix() for i in range(r.estimated)])
                           for name, r in self._robots.items() if r.estimated}
            return
        self._poses = {}
        for name, r in self._robots.items():
            if not r.estimated:
                continue
            first = int(np.searchsorted(keys, np.uint64(self._key(r, 0))))
            sel = rows[first:first + r.estimated]
            if len(sel) != r.estimated or int(keys[first + r.estimated - 1]) != self._key(r, r.estimated - 1):
                raise RuntimeError(f"estimate lacks keyframes of robot {name}")
            P = np.zeros((r.estimated, 4, 4))
            P[:, :3, :3] = sel[:, :9].reshape(-1, 3, 3)
            P[:, :3, 3] = sel[:, 9:]
            P[:, 3, 3] = 1.0
            self._poses[name] = P

    def _aligned_initial(self, comp: dict[str, str], loops: list[_Loop]) -> dict[str, np.ndarray]:
        """Every robot's poses in its (new) component root's frame, for a batch solve.

        Robots whose estimates already share a frame form a group; groups joined by loops are
        moved into the root group's frame by the transform the connecting loops agree on most."""
        init = {name: self._poses_in_frame(name) for name in self._robots}
        group = {name: (r.frame if r.estimated else name) for name, r in self._robots.items()}
        for root in dict.fromkeys(comp.values()):
            members = [n for n in self._robots if comp[n] == root]
            done = {g for n, g in group.items() if n == root}
            if root == MAP_FRAME:
                # the map component: groups already in the map frame stay; the others are
                # placed by their first anchor (then the rest by loops, below)
                done = {MAP_FRAME} & {group[n] for n in members}
                for a in self._anchors:
                    g = group[a.robot]
                    if g in done:
                        continue
                    M = a.T @ _inv_rigid(init[a.robot][a.seq])
                    for n in members:
                        if group[n] == g:
                            init[n] = M @ init[n]
                    done.add(g)
            while True:
                proposals: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
                for lp in loops:
                    ga, gb = group[lp.robot_a], group[lp.robot_b]
                    if comp[lp.robot_a] != root or (ga in done) == (gb in done):
                        continue
                    if ga in done:   # place b's group: M @ init_b = init_a @ T
                        M = init[lp.robot_a][lp.seq_a] @ lp.T @ _inv_rigid(init[lp.robot_b][lp.seq_b])
                        proposals.setdefault(gb, []).append((M, init[lp.robot_b][lp.seq_b]))
                    else:
                        M = init[lp.robot_b][lp.seq_b] @ _inv_rigid(lp.T) @ _inv_rigid(init[lp.robot_a][lp.seq_a])
                        proposals.setdefault(ga, []).append((M, init[lp.robot_a][lp.seq_a]))
                if not proposals:
                    break
                g = min(proposals, key=lambda k: self._robots[k].index)  # deterministic order
                cands = proposals[g]
                support = [sum(_close(M, M2, at2) for M2, at2 in cands) for M, _ in cands]
                M = cands[int(np.argmax(support))][0]
                for n in members:
                    if group[n] == g:
                        init[n] = M @ init[n]
                done.add(g)
        return init

    def _resolve(self, judge: bool) -> None:
        """Batch re-solve: re-initialise merged robots, GNC-judge every loop (``judge``), and
        rebuild iSAM2 from the result."""
        import gtsam

        cfg = self.config
        loops = self._loops if judge else [lp for lp in self._loops if lp.status != "outlier"]
        comp = self._components(loops)
        init = self._aligned_initial(comp, loops)
        if judge and loops:
            weights = self._gnc(comp, init, loops)
            if weights is not None:
                for lp, w in zip(loops, weights):
                    lp.weight = float(w)
                    lp.status = "inlier" if w >= cfg.inlier_weight else "outlier"
                self._loops_at_last_gnc = len(self._loops)
                self._gnc_pending = 0
                self.gnc_runs += 1
                kept = [lp for lp in loops if lp.status == "inlier"]
                comp2 = self._components(kept)
                for root in set(comp2.values()) - set(comp.values()):  # split off: back to own frame
                    M = self._robots[root].odom[0] @ _inv_rigid(init[root][0])
                    for n in self._robots:
                        if comp2[n] == root:
                            init[n] = M @ init[n]
                comp = comp2
        for lp in self._loops:
            if lp.status == "pending":
                lp.status = "provisional" if cfg.robust == "gnc" else "inlier"
        active = [lp for lp in self._loops if lp.status in ("provisional", "inlier")]
        if self._components(active) != comp:  # GNC failed and old outliers had joined groups
            comp = self._components(active)
            init = self._aligned_initial(comp, active)

        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        for name, r in self._robots.items():
            if comp[name] == name:
                graph.add(self._prior(r, r.odom[0], cfg.anchor_sigmas))
            for i in range(1, len(r.odom)):
                graph.add(self._odometry_factor(r, i))
            for i in range(len(r.odom)):
                values.insert(self._key(r, i), gtsam.Pose3(init[name][i]))
            r.estimated = len(r.odom)
            r.frame = comp[name]
        for lp in active:
            graph.add(self._loop_factor(lp, self._kernel_for(lp)))
        for a in self._anchors:
            graph.add(self._anchor_factor(a))
        self._anchors_pending = False
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(cfg.relinearize_threshold)
        params.relinearizeSkip = cfg.relinearize_skip
        self._isam = gtsam.ISAM2(params)
        self._isam.update(graph, values)
        for _ in range(cfg.extra_isam2_updates):
            self._isam.update()
        self._read_estimate(self._isam.calculateEstimate())

    @staticmethod
    def _least_squares(graph, values, factors: list, keep: np.ndarray, lm):
        """LM over the base graph plus the kept loops; chi^2 of every loop at the solution."""
        import gtsam

        g = gtsam.NonlinearFactorGraph(graph)
        for f, k in zip(factors, keep):
            if k:
                g.add(f)
        result = gtsam.LevenbergMarquardtOptimizer(g, values, lm).optimize()
        return result, np.array([2.0 * f.error(result) for f in factors])

    def _gnc(self, comp: dict[str, str], init: dict[str, np.ndarray], loops: list[_Loop]) -> np.ndarray | None:
        """GNC weights (one per loop) over the whole graph; None if gtsam fails."""
        import gtsam

        cfg = self.config
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        for name, r in self._robots.items():
            if comp[name] == name:
                graph.add(self._prior(r, r.odom[0], cfg.anchor_sigmas))
            else:
                graph.add(self._prior(r, init[name][0], cfg.gnc_weak_prior_sigmas))
            for i in range(1, len(r.odom)):
                graph.add(self._odometry_factor(r, i))
            for i in range(len(r.odom)):
                values.insert(self._key(r, i), gtsam.Pose3(init[name][i]))
        for a in self._anchors:      # trusted, like the odometry: known inliers
            graph.add(self._anchor_factor(a))
        known = list(range(graph.size()))
        factors = [self._loop_factor(lp, False) for lp in loops]
        lm = gtsam.LevenbergMarquardtParams()
        lm.setMaxIterations(cfg.lm_max_iterations)
        lm.setRelativeErrorTol(cfg.lm_relative_error_tol)
        threshold = _chi2_quantile(cfg.gnc_inlier_probability, 6)
        try:
            # Fast path: least squares over the loops not rejected before. If that leaves
            # every one of them under the TLS inlier threshold and every rejected one above
            # it, the decisions are a TLS fixed point -- one GNC would keep -- at the cost of
            # one LM solve instead of GNC's dozens. If it fails only through loops never
            # judged before (every old decision still holds), one more try without those of
            # them over the threshold (a new false loop), under the same check: a dropped
            # loop that fits once they are gone fails it and goes on to GNC with the rest.
            keep = np.array([lp.status != "outlier" for lp in loops])
            unjudged = np.array([lp.status in ("pending", "provisional") for lp in loops])
            w = None
            for attempt in range(2 if cfg.fast_path else 0):
                result, chi2 = self._least_squares(graph, values, factors, keep, lm)
                fits = chi2 <= threshold
                if np.all(fits == keep):
                    w = keep.astype(np.float64)
                    break
                if attempt or np.any((fits != keep) & ~unjudged):
                    break          # an old decision no longer holds: a job for GNC
                keep = keep & (fits | ~unjudged)
            if w is None:
                for f in factors:
                    graph.add(f)
                params = gtsam.GncLMParams(lm)
                params.setLossType(gtsam.GncLossType.TLS if cfg.gnc_loss == "TLS" else gtsam.GncLossType.GM)
                params.setKnownInliers(known)
                gnc = gtsam.GncLMOptimizer(graph, values, params)
                gnc.setInlierCostThresholdsAtProbability(cfg.gnc_inlier_probability)
                result = gnc.optimize()
                w = np.asarray(gnc.getWeights(), dtype=np.float64)[len(known):]
                self.gnc_full_runs += 1
        except RuntimeError as exc:  # e.g. an indeterminant system: keep the last decisions
            log.warning("GNC re-solve failed: %s", exc)
            return None
        for name, r in self._robots.items():   # the GNC solution is the next initial estimate
            init[name] = np.stack([result.atPose3(self._key(r, i)).matrix() for i in range(len(r.odom))])
        return w
