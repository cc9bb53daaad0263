"""A procedural town and its traffic, deterministic per seed.

The town is a square grid of two-lane streets (right-hand traffic) with buildings, walls and poles
along the blocks and cars parked at the kerbs. Cars, vans and cyclists follow lanes from one
intersection to the next, turn on circular arcs, stop at some intersections and keep their
distance to whoever drives ahead; pedestrians walk around blocks on the sidewalks and pause now
and then. One vehicle is the ego. World coordinates are a local east-north-up frame in metres with
the road at ``z = 0``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gridgen.synth.lidar import N_BOX_COLUMNS, GroundPattern

HALF_WIDTH = 7.0  # street axis to kerb: two 3.5 m lanes each way incl. the parking strip
LANE_OFFSET = 1.75  # car lane centre, right of the street axis
CYCLE_OFFSET = 3.0  # cyclists ride near the parked cars
PARKING_OFFSET = 4.8
SIDEWALK_OFFSET = 8.5
BUILDING_LINE = 10.0
SIM_DT = 0.05  # s; a divisor of the 0.1 s sweep period
A_DECEL = 2.0  # m/s^2, comfortable braking for curves and stops

# category -> (length, width, height) ranges and a reflectance range
SIZES = {
    "car": ((3.8, 4.8), (1.6, 1.9), (1.4, 1.7), (0.15, 0.85)),
    "van": ((5.0, 5.8), (1.9, 2.1), (2.0, 2.6), (0.2, 0.7)),
    "cyclist": ((1.6, 1.9), (0.55, 0.7), (1.6, 1.85), (0.1, 0.4)),
    "pedestrian": ((0.5, 0.9), (0.5, 0.75), (1.55, 1.9), (0.1, 0.35)),
}


@dataclass(frozen=True)
class StreetGrid:
    """Street axes at ``origin + k * spacing`` (k = 0..n-1) in both x and y."""

    origin: float
    spacing: float
    n: int

    def node(self, i: int, j: int) -> np.ndarray:
        """World xy of intersection (i, j)."""
        return np.array([self.origin + i * self.spacing, self.origin + j * self.spacing])

    def extent(self) -> tuple[float, float]:
        """Lowest and highest coordinate covered by the town, including its outer ring of blocks."""
        return self.origin - self.spacing, self.origin + self.n * self.spacing

    def pattern(self) -> GroundPattern:
        """The ground reflectance pattern of these streets."""
        return GroundPattern(self.origin, self.origin, self.spacing, HALF_WIDTH)


@dataclass
class Path:
    """A planar curve sampled every ``ds`` metres: position, heading and curvature."""

    xy: np.ndarray
    yaw: np.ndarray
    kappa: np.ndarray
    ds: float
    stops: np.ndarray = field(default_factory=lambda: np.zeros(0))  # arc lengths of intersection entries

    @property
    def length(self) -> float:
        """Arc length of the path."""
        return (len(self.xy) - 1) * self.ds

    def at(self, s: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Interpolated (xy, yaw, kappa) at arc length(s) ``s`` (clamped to the path)."""
        u = np.clip(np.asarray(s, dtype=np.float64) / self.ds, 0.0, len(self.xy) - 1.000001)
        i = np.floor(u).astype(np.int64)
        f = u - i
        xy = self.xy[i] * (1 - f)[..., None] + self.xy[i + 1] * f[..., None]
        yaw = self.yaw[i] * (1 - f) + self.yaw[i + 1] * f
        return xy, yaw, self.kappa[i]


def _resample(pieces: list[np.ndarray], curv: list[np.ndarray], ds: float) -> Path:
    pts = np.concatenate(pieces)
    kap = np.concatenate(curv)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    pts, kap = pts[keep], kap[keep]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    su = np.arange(0.0, s[-1], ds)
    xy = np.stack([np.interp(su, s, pts[:, 0]), np.interp(su, s, pts[:, 1])], axis=1)
    k = np.interp(su, s, kap)
    d = np.gradient(xy, axis=0)
    yaw = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    return Path(xy=xy, yaw=yaw, kappa=k, ds=ds)


def _right(d: np.ndarray) -> np.ndarray:
    return np.array([d[1], -d[0]])


def lane_path(
    grid: StreetGrid,
    nodes: list[tuple[int, int]],
    offset: float,
    radii: tuple[float, float],
    start_back: float,
    ds: float = 0.25,
) -> Path:
    """The lane ``offset`` right of the street axes through ``nodes``, turning on arcs at corners.

    ``radii`` are the (right, left) turn radii; the path starts ``start_back`` metres past the first
    node towards the second. ``Path.stops`` holds the arc length where each later node's
    intersection is entered.
    """
    pieces: list[np.ndarray] = []
    curv: list[np.ndarray] = []
    entries: list[np.ndarray] = []
    p0 = grid.node(*nodes[0])
    d0 = (grid.node(*nodes[1]) - p0) / grid.spacing
    cursor = p0 + offset * _right(d0) + start_back * d0
    for k in range(1, len(nodes) - 1):
        node = grid.node(*nodes[k])
        d_in = (node - grid.node(*nodes[k - 1])) / grid.spacing
        d_out = (grid.node(*nodes[k + 1]) - node) / grid.spacing
        if np.allclose(d_in, d_out):
            entries.append(node + offset * _right(d_in) - (HALF_WIDTH + 1.0) * d_in)
            continue
        corner = node + offset * _right(d_in) + offset * _right(d_out)
        is_right = np.allclose(d_out, _right(d_in))
        r = radii[0] if is_right else radii[1]
        entries.append(node + offset * _right(d_in) - max(HALF_WIDTH + 1.0, r + offset + 0.5) * d_in)
        a = corner - r * d_in
        pieces.append(np.linspace(cursor, a, max(int(np.linalg.norm(a - cursor) / 1.0), 2)))
        curv.append(np.zeros(len(pieces[-1])))
        centre = a + r * d_out
        phi = np.linspace(0.0, np.pi / 2, max(int(r * np.pi / 2 / 0.25), 4))
        arc = centre[None, :] - r * np.cos(phi)[:, None] * d_out + r * np.sin(phi)[:, None] * d_in
        pieces.append(arc)
        curv.append(np.full(len(arc), (-1.0 if is_right else 1.0) / r))
        cursor = corner + r * d_out
    last = grid.node(*nodes[-1])
    d_last = (last - grid.node(*nodes[-2])) / grid.spacing
    end = last + offset * _right(d_last)
    pieces.append(np.linspace(cursor, end, max(int(np.linalg.norm(end - cursor) / 1.0), 2)))
    curv.append(np.zeros(len(pieces[-1])))
    path = _resample(pieces, curv, ds)
    if entries:
        e = np.array(entries)
        dist = np.linalg.norm(path.xy[None, :, :] - e[:, None, :], axis=2)
        path.stops = np.argmin(dist, axis=1) * ds
    return path


def random_route(
    grid: StreetGrid,
    rng: np.random.Generator,
    start: tuple[int, int],
    first: tuple[int, int],
    length_m: float,
    p_straight: float = 0.5,
    force_turn_first: bool = False,
) -> list[tuple[int, int]]:
    """Nodes of a random route without U-turns, long enough to cover ``length_m``."""
    nodes = [start, first]
    n_needed = int(length_m / grid.spacing) + 3
    while len(nodes) < n_needed:
        (pi, pj), (ci, cj) = nodes[-2], nodes[-1]
        d = (ci - pi, cj - pj)
        options = []
        for nd in ((d[0], d[1]), (d[1], -d[0]), (-d[1], d[0])):  # straight, right, left
            ni, nj = ci + nd[0], cj + nd[1]
            if 0 <= ni < grid.n and 0 <= nj < grid.n:
                options.append((ni, nj))
        straight = (ci + d[0], cj + d[1])
        turns = [o for o in options if o != straight]
        if force_turn_first and len(nodes) == 2 and turns:
            nxt = turns[int(rng.integers(len(turns)))]
        elif straight in options and (not turns or rng.random() < p_straight):
            nxt = straight
        else:
            nxt = turns[int(rng.integers(len(turns)))]
        nodes.append(nxt)
    return nodes


def block_loop(
    grid: StreetGrid, i: int, j: int, offset: float, clockwise: bool, laps: int, ds: float = 0.25
) -> Path:
    """``laps`` sidewalk loops ``offset`` from the street axes around block (i, j), rounded corners."""
    lo = grid.node(i, j) + offset
    hi = grid.node(i + 1, j + 1) - offset
    r = 1.5
    pieces = []
    centres = [(hi[0] - r, lo[1] + r), (hi[0] - r, hi[1] - r), (lo[0] + r, hi[1] - r), (lo[0] + r, lo[1] + r)]
    start_angles = [-np.pi / 2, 0.0, np.pi / 2, np.pi]
    for k in range(4):
        cx, cy = centres[k]
        phi = start_angles[k] + np.linspace(0.0, np.pi / 2, 10)
        arc = np.stack([cx + r * np.cos(phi), cy + r * np.sin(phi)], axis=1)
        pieces.append(arc)
    loop = np.concatenate(pieces + [pieces[0][:1]])
    if clockwise:
        loop = loop[::-1]
    laps_xy = [loop] + [loop[1:]] * (laps - 1)
    return _resample(laps_xy, [np.zeros(len(p)) for p in laps_xy], ds)  # walkers ignore curvature


@dataclass
class Agent:
    """A labelled object: its category, size, reflectance and where it is at every simulation step."""

    track_id: int
    category: str
    size: np.ndarray  # length, width, height
    reflectance: float
    xy: np.ndarray  # (n_steps, 2)
    yaw: np.ndarray  # (n_steps,)
    speed: np.ndarray  # (n_steps,)


@dataclass
class EgoMotion:
    """The ego's path, speed and acceleration at every simulation step."""

    xy: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    accel: np.ndarray
    kappa: np.ndarray


@dataclass
class Town:
    """Everything in the world: static boxes, labelled agents (parked cars included) and the ego."""

    grid: StreetGrid
    static_boxes: np.ndarray  # (M, N_BOX_COLUMNS) buildings, walls, poles (unlabelled)
    agents: list[Agent]
    ego: EgoMotion
    dt: float = SIM_DT

    def __post_init__(self) -> None:
        self.track_ids = np.array([a.track_id for a in self.agents], dtype=np.int64)
        self.categories = np.array([a.category.encode() for a in self.agents], dtype="S16")
        self.sizes = np.array([a.size for a in self.agents], dtype=np.float64).reshape(-1, 3)
        self.reflectances = np.array([a.reflectance for a in self.agents], dtype=np.float64)
        self.xy = np.stack([a.xy for a in self.agents], axis=1)  # (n_steps, n_agents, 2)
        self.yaw = np.stack([a.yaw for a in self.agents], axis=1)
        self.speed = np.stack([a.speed for a in self.agents], axis=1)

    def agent_boxes(self, step: int) -> np.ndarray:
        """Ray-caster rows of every agent at simulation step ``step``."""
        rows = np.empty((len(self.agents), N_BOX_COLUMNS))
        half = self.sizes / 2.0
        rows[:, 0:2] = self.xy[step]
        rows[:, 2] = half[:, 2]
        rows[:, 3:6] = half
        rows[:, 6] = np.cos(self.yaw[step])
        rows[:, 7] = np.sin(self.yaw[step])
        rows[:, 8] = self.reflectances
        return rows


def _box_row(x: float, y: float, size: np.ndarray, yaw: float, refl: float) -> np.ndarray:
    """Ray-caster row of a box of ``size`` (length, width, height) standing on the road."""
    half = np.asarray(size) / 2.0
    return np.array([x, y, half[2], half[0], half[1], half[2], np.cos(yaw), np.sin(yaw), refl])


def _sample_size(rng: np.random.Generator, category: str) -> tuple[np.ndarray, float]:
    lr, wr, hr, rr = SIZES[category]
    return np.array([rng.uniform(*lr), rng.uniform(*wr), rng.uniform(*hr)]), float(rng.uniform(*rr))


def _static_scene(
    grid: StreetGrid, rng: np.random.Generator
) -> tuple[np.ndarray, list[tuple[float, float, float]]]:
    """Buildings, walls and poles along every block edge, and the parking slots that are taken."""
    rows: list[np.ndarray] = []
    parked: list[tuple[float, float, float]] = []
    for bi in range(-1, grid.n):
        for bj in range(-1, grid.n):
            lo = grid.node(bi, bj) + BUILDING_LINE
            hi = grid.node(bi + 1, bj + 1) - BUILDING_LINE
            _fill_block(rows, lo, hi, rng)
    # kerbside parking and poles along every street segment, both sides
    for k in range(grid.n):
        for m in range(grid.n - 1):
            for horizontal in (True, False):
                a = grid.origin + m * grid.spacing + 16.0
                b = grid.origin + (m + 1) * grid.spacing - 16.0
                axis = grid.origin + k * grid.spacing
                for side in (-1.0, 1.0):
                    s = a
                    while s < b - 5.0:
                        if rng.random() < 0.45:
                            off = axis + side * PARKING_OFFSET + rng.normal(0.0, 0.1)
                            if horizontal:
                                yaw = (0.0 if side < 0 else np.pi) + rng.normal(0.0, 0.03)
                            else:
                                yaw = (np.pi / 2 if side > 0 else -np.pi / 2) + rng.normal(0.0, 0.03)
                            parked.append((s + 3.0, off, yaw) if horizontal else (off, s + 3.0, yaw))
                        s += rng.uniform(6.0, 7.5)
                    p = a + rng.uniform(0.0, 10.0)
                    while p < b:
                        r = 0.15 if rng.random() < 0.7 else 0.35  # poles and tree trunks
                        off = axis + side * (HALF_WIDTH + 0.4)
                        x, y = (p, off) if horizontal else (off, p)
                        rows.append(
                            _box_row(
                                x,
                                y,
                                np.array([2 * r, 2 * r, rng.uniform(3.0, 7.0)]),
                                0.0,
                                rng.uniform(0.2, 0.5),
                            )
                        )
                        p += rng.uniform(12.0, 30.0)
    return np.array(rows), parked


def _fill_block(rows: list[np.ndarray], lo: np.ndarray, hi: np.ndarray, rng: np.random.Generator) -> None:
    """Buildings (or walls in the gaps) along the four edges of one block, axis-aligned."""
    width = hi - lo
    if width[0] < 8.0 or width[1] < 8.0:
        return
    for edge in range(4):
        horizontal = edge in (0, 2)
        a, b = (lo[0], hi[0]) if horizontal else (lo[1], hi[1])
        s = a
        while s < b - 3.0:
            w = min(rng.uniform(8.0, 26.0), b - s)
            kind = rng.random()
            setback = rng.uniform(0.0, 3.0)
            if kind < 0.72:
                depth = min(rng.uniform(8.0, 16.0), (width[1] if horizontal else width[0]) / 2.0)
                height = rng.uniform(4.0, 22.0)
                refl = rng.uniform(0.15, 0.6)
            elif kind < 0.9:
                depth, height, refl, setback = 0.3, rng.uniform(1.0, 2.6), rng.uniform(0.2, 0.7), 0.0
            else:
                s += w
                continue
            along = s + w / 2.0
            if horizontal:
                y = lo[1] + setback + depth / 2 if edge == 0 else hi[1] - setback - depth / 2
                rows.append(_box_row(along, y, np.array([w, depth, height]), 0.0, refl))
            else:
                x = lo[0] + setback + depth / 2 if edge == 3 else hi[0] - setback - depth / 2
                rows.append(_box_row(x, along, np.array([w, depth, height]), np.pi / 2, refl))
            s += w + rng.uniform(0.0, 4.0)


@dataclass
class _Driver:
    path: Path
    cruise: float
    a_lat: float
    length: float
    ego: bool
    stops: list[tuple[float, float]]  # (arc length, wait seconds)
    profile: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        ds = self.path.ds
        vlim = np.minimum(self.cruise, np.sqrt(self.a_lat / np.maximum(np.abs(self.path.kappa), 1e-6)))
        # brake in time for every curve at A_DECEL: v_i^2 = min_{j >= i} (vlim_j^2 + 2 a ds (j - i))
        j = np.arange(len(vlim)) * (2.0 * A_DECEL * ds)
        reach = np.minimum.accumulate((vlim**2 + j)[::-1])[::-1] - j
        self.profile = np.sqrt(np.maximum(reach, 0.0))


def _padded(rows: list[np.ndarray], fill: float) -> np.ndarray:
    out = np.full((len(rows), max(len(r) for r in rows)), fill)
    for k, r in enumerate(rows):
        out[k, : len(r)] = r
        if fill != np.inf and len(r):
            out[k, len(r) :] = r[-1]
    return out


def _simulate_drivers(
    drivers: list[_Driver], s0: np.ndarray, n_steps: int, dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Longitudinal control of all lane followers at once: curve speed, stops and car following.

    Driver 0 is the ego. Each step a driver's speed is capped by its path's speed profile, by the
    gap to whoever drives ahead in its lane and by its next stop; vehicles just ahead of the ego
    give way by driving at least as fast as it.
    """
    n = len(drivers)
    ar = np.arange(n)
    ds = drivers[0].path.ds
    px = _padded([d.path.xy[:, 0] for d in drivers], 0.0)
    py = _padded([d.path.xy[:, 1] for d in drivers], 0.0)
    pyaw = _padded([d.path.yaw for d in drivers], 0.0)
    prof = _padded([d.profile for d in drivers], 0.0)
    last = np.array([len(d.profile) - 1 for d in drivers])
    path_len = np.array([d.path.length for d in drivers])
    lengths = np.array([d.length for d in drivers])
    a_max = np.where([d.ego for d in drivers], 1.5, 2.0)
    s = np.array(s0, dtype=np.float64)
    pending = [[st for st in d.stops if st[0] > s[i] + 5.0] for i, d in enumerate(drivers)]
    stop_s = _padded([np.array([st[0] for st in p] + [np.inf]) for p in pending], np.inf)
    stop_wait = _padded([np.array([st[1] for st in p] + [0.0]) for p in pending], np.inf)
    ptr = np.zeros(n, dtype=np.int64)
    wait = np.zeros(n)
    v = prof[ar, np.minimum((s / ds).astype(np.int64), last)] * 0.9
    v_prev = v.copy()
    S, V, A = np.zeros((n_steps, n)), np.zeros((n_steps, n)), np.zeros((n_steps, n))
    for k in range(n_steps):
        u = np.minimum(s / ds, last - 1e-9)
        i = u.astype(np.int64)
        f = u - i
        i1 = np.minimum(i + 1, last)
        xy = np.stack([px[ar, i] * (1 - f) + px[ar, i1] * f, py[ar, i] * (1 - f) + py[ar, i1] * f], axis=1)
        yaw = pyaw[ar, i] * (1 - f) + pyaw[ar, i1] * f
        S[k], V[k] = s, v
        A[k] = (v - v_prev) / dt if k else 0.0
        h = np.stack([np.cos(yaw), np.sin(yaw)], axis=1)
        rel = xy[None, :, :] - xy[:, None, :]
        fwd = np.einsum("ijk,ik->ij", rel, h)
        lat = rel[:, :, 0] * -h[:, None, 1] + rel[:, :, 1] * h[:, None, 0]
        aligned = (h @ h.T) > 0.5
        ahead = (fwd > 0.0) & (fwd < 30.0) & (np.abs(lat) < 1.1) & aligned
        gap = np.where(ahead, fwd - (lengths[:, None] + lengths[None, :]) / 2.0, np.inf).min(axis=1)
        pushed = (fwd[0] > 0.0) & (fwd[0] < 35.0) & (np.abs(lat[0]) < 1.8) & aligned[0]
        cap = prof[ar, np.minimum(i, last)]
        cap = np.where(np.isfinite(gap), np.minimum(cap, np.maximum(0.0, (gap - 2.5) / 1.3)), cap)
        dist = stop_s[ar, ptr] - s
        stop_cap = np.sqrt(2.0 * A_DECEL * np.maximum(np.where(np.isfinite(dist), dist, 1e9) - 0.5, 0.0))
        cap = np.minimum(cap, stop_cap)
        at_stop = (dist < 1.0) & (v < 0.3) & ~pushed
        wait = np.where(at_stop, wait + dt, wait)
        released = at_stop & (wait >= stop_wait[ar, ptr])
        ptr = np.where(released, ptr + 1, ptr)
        wait = np.where(released, 0.0, wait)
        v_prev = v
        v_new = np.where(v < cap, np.minimum(cap, v + a_max * dt), np.maximum(cap, v - 6.0 * dt))
        v_new = np.where(pushed, np.maximum(v, np.minimum(v_new[0] + 1.0, v + 4.0 * dt)), v_new)
        v = v_new
        s = np.minimum(s + v * dt, path_len)
    return S, V, A


def build_town(seed: int, n_frames: int, frame_dt: float = 0.1) -> Town:
    """The town, its traffic and the ego motion for a drive of ``n_frames`` sweeps, from ``seed``."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5EED]))
    grid = StreetGrid(origin=0.0, spacing=float(rng.uniform(70.0, 95.0)), n=6)
    static_boxes, parked = _static_scene(grid, rng)
    duration = n_frames * frame_dt + 1.0
    n_steps = int(round(duration / SIM_DT)) + 1

    # ego: start on an inner street 30-50 m before an intersection, turn there
    ei, ej = int(rng.integers(1, grid.n - 1)), int(rng.integers(1, grid.n - 1))
    dirs = [(1, 0), (0, 1), (-1, 0), (0, -1)]
    dd = dirs[int(rng.integers(4))]
    first = (ei + dd[0], ej + dd[1])
    ego_cruise = float(rng.uniform(9.0, 12.0))
    route = random_route(
        grid, rng, (ei, ej), first, 1.3 * ego_cruise * duration + 3 * grid.spacing, force_turn_first=True
    )
    back = grid.spacing - float(rng.uniform(30.0, 50.0))
    ego_path = lane_path(grid, route, LANE_OFFSET, (10.0, 12.0), back)
    drivers = [_Driver(ego_path, ego_cruise, 2.5, 4.5, True, [])]
    s0 = [0.0]
    kinds = []
    # traffic concentrates where the ego will drive, so that the sensor sees plenty of it
    focus = route[: int(ego_cruise * duration / grid.spacing) + 3]
    if rng.random() < 0.75:  # a car leading the ego along its own route
        size, refl = _sample_size(rng, "car")
        lead_cruise = float(np.clip(ego_cruise + rng.uniform(-1.5, 1.0), 7.0, 12.0))
        drivers.append(_Driver(ego_path, lead_cruise, 2.5, float(size[0]), False, []))
        s0.append(float(rng.uniform(25.0, 45.0)))
        kinds.append(("car", size, refl))
    n_cars = int(rng.integers(50, 71))
    n_cyclists = int(rng.integers(10, 19))
    for kind in ["car"] * n_cars + ["cyclist"] * n_cyclists:
        if kind == "car" and rng.random() < 0.15:
            kind = "van"
        for _attempt in range(20):
            if rng.random() < 0.6:
                si, sj = focus[int(rng.integers(len(focus)))]
            else:
                si, sj = int(rng.integers(grid.n)), int(rng.integers(grid.n))
            options = [(si + a, sj + b) for a, b in dirs if 0 <= si + a < grid.n and 0 <= sj + b < grid.n]
            nxt = options[int(rng.integers(len(options)))]
            cruise = float(rng.uniform(7.0, 13.0)) if kind != "cyclist" else float(rng.uniform(3.0, 6.5))
            offset = LANE_OFFSET if kind != "cyclist" else CYCLE_OFFSET
            start_back = float(rng.uniform(HALF_WIDTH + 12.0, grid.spacing - 20.0))
            nodes = random_route(grid, rng, (si, sj), nxt, 1.3 * cruise * duration + 3 * grid.spacing)
            radii = (10.0, 12.0) if kind != "cyclist" else (7.0, 10.0)
            path = lane_path(grid, nodes, offset, radii, start_back)
            p0, y0, _ = path.at(0.0)
            if not _clear(p0, y0, drivers, s0):
                continue
            size, refl = _sample_size(rng, kind)
            stops = [
                (float(st), float(rng.uniform(1.0, 5.0)))
                for st in path.stops
                if rng.random() < 0.35 and not _on_path(path.at(st)[0], ego_path)
            ]
            a_lat = 2.5 if kind != "cyclist" else 1.8
            drivers.append(_Driver(path, cruise, a_lat, float(size[0]), False, stops))
            s0.append(0.0)
            kinds.append((kind, size, refl))
            break
    S, V, A = _simulate_drivers(drivers, np.array(s0), n_steps, SIM_DT)

    agents: list[Agent] = []
    for k, (kind, size, refl) in enumerate(kinds, start=1):
        xy, yaw, _ = drivers[k].path.at(S[:, k])
        agents.append(Agent(len(agents), kind, size, refl, xy, yaw, V[:, k]))
    for x, y, yaw in parked:
        size, refl = _sample_size(rng, "car" if rng.random() < 0.85 else "van")
        agents.append(
            Agent(
                len(agents),
                "car" if size[0] < 5.0 else "van",
                size,
                refl,
                np.tile([x, y], (n_steps, 1)),
                np.full(n_steps, yaw),
                np.zeros(n_steps),
            )
        )
    agents.extend(_pedestrians(grid, rng, n_steps, len(agents), duration, focus))
    exy, eyaw, ekap = ego_path.at(S[:, 0])
    ego = EgoMotion(xy=exy, yaw=eyaw, speed=V[:, 0], accel=_smooth(A[:, 0]), kappa=ekap)
    return Town(grid=grid, static_boxes=static_boxes, agents=agents, ego=ego)


def _smooth(a: np.ndarray, width: int = 5) -> np.ndarray:
    kernel = np.ones(width) / width
    return np.convolve(np.pad(a, width // 2, mode="edge"), kernel, mode="valid")


def _on_path(xy: np.ndarray, path: Path, tol: float = 2.0) -> bool:
    """Whether ``xy`` lies within ``tol`` of ``path`` (stops there would block the ego)."""
    return bool(np.min(np.hypot(path.xy[:, 0] - xy[0], path.xy[:, 1] - xy[1])) < tol)


def _clear(p: np.ndarray, yaw: float, drivers: list[_Driver], s0: list[float]) -> bool:
    """Whether a new vehicle at ``p`` keeps 10 m from the others and out of the ego's first 60 m."""
    for d, s in zip(drivers, s0, strict=True):
        q, qy, _ = d.path.at(s)
        rel = p - q
        if np.linalg.norm(rel) < 10.0:
            return False
        if d.ego:
            h = np.array([np.cos(qy), np.sin(qy)])
            fwd = rel @ h
            if -15.0 < fwd < 60.0 and abs(rel @ np.array([-h[1], h[0]])) < 2.5:
                return False
    return True


def _pedestrians(
    grid: StreetGrid,
    rng: np.random.Generator,
    n_steps: int,
    first_id: int,
    duration: float,
    focus: list[tuple[int, int]],
) -> list[Agent]:
    """Walkers looping around blocks on the sidewalks, pausing now and then; some stand still."""
    out: list[Agent] = []
    n = int(rng.integers(45, 70))
    t = np.arange(n_steps) * SIM_DT
    for k in range(n):
        if rng.random() < 0.6:  # mostly on the blocks around the ego's route
            ni, nj = focus[int(rng.integers(len(focus)))]
            bi = int(np.clip(ni - int(rng.integers(2)), 0, grid.n - 2))
            bj = int(np.clip(nj - int(rng.integers(2)), 0, grid.n - 2))
        else:
            bi, bj = int(rng.integers(grid.n - 1)), int(rng.integers(grid.n - 1))
        offset = SIDEWALK_OFFSET + rng.uniform(-0.3, 0.6)  # clear of the kerbside poles
        laps = 2 + int(1.7 * duration / (4.0 * (grid.spacing - 2.0 * offset)))
        path = block_loop(grid, bi, bj, offset, clockwise=bool(rng.random() < 0.5), laps=laps)
        speed = 0.0 if rng.random() < 0.15 else float(rng.uniform(0.8, 1.7))
        v = np.full(n_steps, speed)
        for _ in range(int(rng.integers(0, 3))):  # pauses
            t0, dur = rng.uniform(0.0, t[-1] + 1.0), rng.uniform(1.0, 6.0)
            v[(t >= t0) & (t < t0 + dur)] = 0.0
        s = rng.uniform(0.0, path.length / 3.0) + np.concatenate([[0.0], np.cumsum(v[:-1]) * SIM_DT])
        xy, yaw, _ = path.at(s)
        size, refl = _sample_size(rng, "pedestrian")
        out.append(Agent(first_id + k, "pedestrian", size, refl, xy, yaw, v))
    return out
