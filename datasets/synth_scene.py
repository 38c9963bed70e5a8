"""Procedural street scenes and vectorised ray casting for the synthetic snowfall generator.

A scene is a straight street in its own frame (x along the street, z = 0 on the ground): a
road strip, snow-covered verges (SemanticKITTI 111, accumulated snow), rows of buildings,
parked cars, poles with signs and trees. Every solid is a *vertical prism* (an axis-aligned
box or a vertical cylinder between two heights); tree crowns and hedges are porous prisms in
which a beam travels an exponentially distributed depth (Beer-Lambert canopy, extinction
``kappa`` per metre) before it hits a leaf or twig.

Ray casting exploits that every beam of one firing column shares its horizontal direction:
the 2-D entry/exit distances of a column against every prism are computed once per column
(``n_az x n_prisms``, cheap), and only the (column, prism) pairs that meet in 2-D are
broadcast over the rings. No Python loop runs over rays; the only loops are over a handful of
ground patches.

Reflectances are diffuse reflectances at 905 nm, order-of-magnitude values (**unverified**; no
single source): road 0.15 (wet asphalt with slush), accumulated snow on the verges 0.45 (old,
compacted, dirty snow; fresh snow is about 0.8-0.9 in the near infrared), bare terrain 0.2,
facades U(0.2, 0.5), car paint U(0.05, 0.6) (cabin 0.6x: glass), poles U(0.1, 0.25), signs
U(0.3, 0.8), foliage U(0.2, 0.4) (leaves' NIR plateau is about 0.4-0.5, winter canopies are
darker), bark U(0.15, 0.3), far field U(0.2, 0.4). Foliage extinction kappa: crowns
U(0.6, 2.0) /m, hedges U(1.5, 3.0) /m, far-field forest U(0.3, 1.0) /m (estimates). The far
field (forest edges, distant blocks at 40-120 m) is labelled 0, as WADS leaves such returns
unlabelled. Layout (street widths, setbacks, spacings, heights) is drawn from the uniform
ranges in :func:`make_street_scene`.
The SemanticKITTI ids are those of the SemanticKITTI label map (semantic-kitti.yaml).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["SEMANTIC", "Scene", "make_street_scene", "cast_rays", "RayHits"]

# SemanticKITTI ids used by the generator (110 / 111 are the WADS additions).
SEMANTIC = {
    "unlabeled": 0, "car": 10, "road": 40, "building": 50, "vegetation": 70, "trunk": 71,
    "terrain": 72, "pole": 80, "traffic-sign": 81, "snow": 110, "accumulated-snow": 111,
}

# Diffuse reflectance at 905 nm per ground material (see module docstring; unverified).
RHO_ROAD = 0.15        # wet asphalt with slush
RHO_GROUND_SNOW = 0.45  # old, compacted, partly dirty snow on verges
RHO_TERRAIN = 0.2      # bare soil / leaf litter under trees


@dataclass
class Scene:
    """Prisms in the street frame (metres; z = 0 is the ground)."""

    # Boxes: (B, 6) x0, x1, y0, y1, z0, z1
    boxes: np.ndarray
    box_sem: np.ndarray      # (B,) uint32
    box_rho: np.ndarray      # (B,) float64
    box_kappa: np.ndarray    # (B,) float64, 0 = solid, else foliage extinction 1/m
    # Vertical cylinders: (C, 5) cx, cy, radius, z0, z1
    cyls: np.ndarray
    cyl_sem: np.ndarray
    cyl_rho: np.ndarray
    cyl_kappa: np.ndarray
    road_y: float            # road centre line (street frame y)
    road_half_width: float
    patches: np.ndarray      # (K, 3) cx, cy, radius of bare terrain under trees
    yaw: float               # street direction relative to the sensor's x axis, radians


EXTENT_M = 140.0  # street half length, metres


class _SceneBuilder:
    """Collects the prisms of one street; every method draws from ``rng`` in a fixed order,
    so one seed always gives one scene."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.boxes, self.bsem, self.brho, self.bkap = [], [], [], []
        self.cyls, self.csem, self.crho, self.ckap = [], [], [], []
        self.patches = []
        self.road_y = float(rng.uniform(-2.0, 2.0))
        self.hw = float(rng.uniform(3.5, 6.0))

    def add_box(self, x0, x1, y0, y1, z0, z1, sem, rho, kappa=0.0):
        self.boxes.append((min(x0, x1), max(x0, x1), min(y0, y1), max(y0, y1), z0, z1))
        self.bsem.append(sem)
        self.brho.append(rho)
        self.bkap.append(kappa)

    def add_cyl(self, cx, cy, r, z0, z1, sem, rho, kappa=0.0):
        self.cyls.append((cx, cy, r, z0, z1))
        self.csem.append(sem)
        self.crho.append(rho)
        self.ckap.append(kappa)

    def add_tree(self, cx, cy):
        rng = self.rng
        trunk_h = rng.uniform(1.8, 3.2)
        self.add_cyl(cx, cy, rng.uniform(0.1, 0.3), 0.0, trunk_h, SEMANTIC["trunk"], rng.uniform(0.15, 0.3))
        crown_r = rng.uniform(1.5, 4.0)
        self.add_cyl(cx, cy, crown_r, trunk_h - 0.4, trunk_h + rng.uniform(3.0, 10.0),
                     SEMANTIC["vegetation"], rng.uniform(0.2, 0.4), kappa=rng.uniform(0.6, 2.0))
        self.patches.append((cx, cy, 0.7 * crown_r))

    def add_car(self, x0, y_centre, length, width, rho, cab_x0, cab_x1):
        """A car body from ``x0`` and its cabin from ``cab_x0`` to ``cab_x1`` (0.6x the paint's
        reflectance: glass)."""
        rng = self.rng
        self.add_box(x0, x0 + length, y_centre - width / 2, y_centre + width / 2, 0.25,
                     rng.uniform(0.8, 1.0), SEMANTIC["car"], rho)
        self.add_box(cab_x0, cab_x1, y_centre - width / 2 + 0.1,
                     y_centre + width / 2 - 0.1, 0.9, rng.uniform(1.4, 1.6), SEMANTIC["car"], rho * 0.6)

    def side(self, side: float) -> None:
        """Buildings, parked cars, poles and trees on one side (-1 or +1) of the road."""
        edge = self.road_y + side * self.hw              # road edge on this side
        setback = self.rng.uniform(5.0, 20.0)            # verge / sidewalk width
        front = edge + side * setback                    # building line
        self.buildings(side, front)
        self.parked_cars(side, edge)
        self.poles(side, edge)
        self.street_trees(side, edge, setback)

    def buildings(self, side: float, front: float) -> None:
        """Buildings with gaps; a gap may hold trees or a building further back."""
        rng = self.rng
        x = -EXTENT_M
        while x < EXTENT_M:
            length = rng.uniform(8.0, 35.0)
            if rng.random() < 0.5:
                self.front_building(side, front, x, length)
            else:
                back = front + side * rng.uniform(10.0, 40.0)
                self.add_box(x, x + length, back, back + side * rng.uniform(8.0, 20.0), 0.0,
                             rng.uniform(4.0, 20.0), SEMANTIC["building"], rng.uniform(0.2, 0.5))
                for tx in np.arange(x + 3.0, x + length - 2.0, rng.uniform(5.0, 10.0)):
                    if rng.random() < 0.6:
                        self.add_tree(tx + rng.uniform(-1, 1), front + side * rng.uniform(2.0, 8.0))
            x += length + (rng.uniform(2.0, 15.0) if rng.random() < 0.5 else 0.0)

    def front_building(self, side: float, front: float, x: float, length: float) -> None:
        rng = self.rng
        depth = rng.uniform(8.0, 25.0)
        off = rng.uniform(0.0, 3.0)
        y0 = front + side * off
        self.add_box(x, x + length, y0, y0 + side * depth, 0.0, rng.uniform(3.0, 12.0),
                     SEMANTIC["building"], rng.uniform(0.2, 0.5))
        if rng.random() < 0.25:  # hedge in front of the building
            self.add_box(x + 1.0, x + length - 1.0, y0 - side * 1.2, y0 - side * 0.4, 0.0,
                         rng.uniform(0.8, 1.6), SEMANTIC["vegetation"], rng.uniform(0.2, 0.4),
                         kappa=rng.uniform(1.5, 3.0))

    def parked_cars(self, side: float, edge: float) -> None:
        """Parked cars just inside the road edge (kept clear of the sensor at the origin)."""
        rng = self.rng
        y_car = edge - side * 1.1
        p_park = rng.uniform(0.0, 0.5)  # parking occupancy of this side
        if abs(y_car) <= 2.3:
            return
        x = -70.0 + rng.uniform(0, 6)
        while x < 70.0:
            if rng.random() < p_park:
                length, width = rng.uniform(3.9, 5.0), rng.uniform(1.7, 1.95)
                rho = rng.uniform(0.05, 0.6)
                self.add_car(x, y_car, length, width, rho, x + 0.2 * length, x + 0.2 * length + 0.55 * length)
                x += length + rng.uniform(0.8, 3.0)
            else:
                x += rng.uniform(4.0, 10.0)

    def poles(self, side: float, edge: float) -> None:
        """Poles on the verge, some with a sign plate."""
        rng = self.rng
        vy = edge + side * rng.uniform(0.5, 1.5)
        x = -EXTENT_M + rng.uniform(0, 20)
        while x < EXTENT_M:
            self.add_cyl(x, vy, rng.uniform(0.07, 0.15), 0.0, rng.uniform(4.0, 9.0), SEMANTIC["pole"],
                         rng.uniform(0.1, 0.25))
            if rng.random() < 0.3:
                self.add_box(x - 0.3, x + 0.3, vy - 0.03, vy + 0.03, 2.0, 2.6, SEMANTIC["traffic-sign"],
                             rng.uniform(0.3, 0.8))
            x += rng.uniform(15.0, 35.0)

    def street_trees(self, side: float, edge: float, setback: float) -> None:
        rng = self.rng
        x = -EXTENT_M + rng.uniform(0, 10)
        while x < EXTENT_M:
            if rng.random() < 0.45:
                self.add_tree(x, edge + side * rng.uniform(1.5, max(1.6, setback - 1.0)))
            x += rng.uniform(7.0, 16.0)

    def far_field(self, n_far: int = 24) -> None:
        """Forest edges and distant blocks all around, 40-120 m away: WADS labels such
        returns 0 (unlabelled, median range about 76 m in wads-mini)."""
        rng, road_y = self.rng, self.road_y
        ang = (np.arange(n_far) + rng.uniform(0, 1, n_far)) * (2 * np.pi / n_far)
        dist = rng.uniform(40.0, 120.0, n_far)
        for a_, d_ in zip(ang, dist, strict=True):
            if rng.random() < 0.8:
                cx, cy = d_ * np.cos(a_), road_y + d_ * np.sin(a_)
                if abs(cy - road_y) < self.hw + 2:  # keep the road itself open
                    continue
                self.add_cyl(cx, cy, rng.uniform(8.0, 20.0), 0.0, rng.uniform(10.0, 30.0), SEMANTIC["unlabeled"],
                             rng.uniform(0.2, 0.4), kappa=rng.uniform(0.3, 1.0))

    def traffic(self) -> None:
        """Cars on the road, kept at least 6 m ahead or behind the sensor."""
        rng = self.rng
        for _ in range(int(rng.integers(0, 3))):
            x0 = rng.choice([-1.0, 1.0]) * rng.uniform(6.0, 40.0)
            lane = self.road_y + rng.choice([-1.0, 1.0]) * self.hw * 0.5
            length, width = rng.uniform(3.9, 5.0), rng.uniform(1.7, 1.95)
            rho = rng.uniform(0.05, 0.6)
            self.add_car(x0, lane, length, width, rho, x0 + 0.2 * length, x0 + 0.75 * length)

    def scene(self) -> Scene:
        def f(a, w=6):
            return np.asarray(a, dtype=np.float64).reshape(-1, w)

        return Scene(
            boxes=f(self.boxes), box_sem=np.asarray(self.bsem, np.uint32), box_rho=np.asarray(self.brho),
            box_kappa=np.asarray(self.bkap), cyls=f(self.cyls, 5), cyl_sem=np.asarray(self.csem, np.uint32),
            cyl_rho=np.asarray(self.crho), cyl_kappa=np.asarray(self.ckap), road_y=self.road_y,
            road_half_width=self.hw, patches=f(self.patches, 3), yaw=float(self.rng.uniform(0, 2 * np.pi)),
        )


def make_street_scene(rng: np.random.Generator) -> Scene:
    """A random street: road, verges, two building rows with gaps, cars, poles, trees."""
    b = _SceneBuilder(rng)
    for side in (-1.0, 1.0):
        b.side(side)
    b.far_field()
    b.traffic()
    return b.scene()


@dataclass
class RayHits:
    """First surface hit of every beam, on the (rings, columns) grid, and the first *solid*
    surface behind it (differs from the first hit where a beam meets foliage first)."""

    t: np.ndarray       # (R, A) float64 range along the beam, inf where nothing is hit
    sem: np.ndarray     # (R, A) uint32 SemanticKITTI id (0 where nothing is hit)
    rho: np.ndarray     # (R, A) float64 diffuse reflectance
    cosi: np.ndarray    # (R, A) float64 cosine of the incidence angle
    porous: np.ndarray  # (R, A) bool: the first hit is foliage (partial beam)
    t2: np.ndarray      # (R, A) first solid surface (ground included), inf where none
    sem2: np.ndarray
    rho2: np.ndarray
    cosi2: np.ndarray


def _prisms_2d(scene: Scene, ux: np.ndarray, uy: np.ndarray):
    """2-D entry/exit distances of every column direction against every prism.

    Returns s_in, s_out, un (A, P): horizontal distances and |u . n| of the side face
    hit on entry.
    """
    eps = 1e-12
    uxs = np.where(np.abs(ux) < eps, eps, ux)[:, None]  # (A, 1)
    uys = np.where(np.abs(uy) < eps, eps, uy)[:, None]
    b = scene.boxes  # (B, 6)
    tx0, tx1 = b[None, :, 0] / uxs, b[None, :, 1] / uxs  # (A, B)
    ty0, ty1 = b[None, :, 2] / uys, b[None, :, 3] / uys
    txn, txf = np.minimum(tx0, tx1), np.maximum(tx0, tx1)
    tyn, tyf = np.minimum(ty0, ty1), np.maximum(ty0, ty1)
    s_in_b = np.maximum(txn, tyn)
    s_out_b = np.minimum(txf, tyf)
    un_b = np.where(txn > tyn, np.abs(ux)[:, None], np.abs(uy)[:, None])
    c = scene.cyls  # (C, 5)
    bb = ux[:, None] * c[None, :, 0] + uy[:, None] * c[None, :, 1]  # (A, C)
    cc = c[None, :, 0] ** 2 + c[None, :, 1] ** 2 - c[None, :, 2] ** 2
    disc = bb * bb - cc
    sq = np.sqrt(np.maximum(disc, 0.0))
    s_in_c = np.where(disc > 0, bb - sq, np.inf)
    s_out_c = np.where(disc > 0, bb + sq, -np.inf)
    un_c = sq / c[None, :, 2]
    return (np.concatenate([s_in_b, s_in_c], 1), np.concatenate([s_out_b, s_out_c], 1),
            np.concatenate([un_b, un_c], 1))


def cast_rays(scene: Scene, elev_rad: np.ndarray, az_rad: np.ndarray, height_m: float,
              rng: np.random.Generator) -> RayHits:
    """Nearest hit of every beam (rings ``elev_rad`` (R,) x columns ``az_rad`` (A,)).

    ``az_rad`` is in the sensor frame; the scene is turned by ``scene.yaw``. The sensor's
    optical centre is ``height_m`` above the ground.
    """
    R, A = len(elev_rad), len(az_rad)
    phi = az_rad + scene.yaw
    ux, uy = np.cos(phi), np.sin(phi)             # (A,) horizontal direction in the street frame
    sin_e, cos_e = np.sin(elev_rad), np.cos(elev_rad)  # (R,)
    tan_e = sin_e / cos_e
    tan_e = np.where(np.abs(tan_e) < 1e-12, 1e-12, tan_e)

    t = np.full((R, A), np.inf)
    sem = np.zeros((R, A), np.uint32)
    rho = np.zeros((R, A))
    cosi = np.zeros((R, A))

    # Ground plane z = -h (sensor frame): s = h / -tan(e) for downward beams.
    down = sin_e < 0
    s_g = np.where(down, height_m / np.where(down, -tan_e, 1.0), np.inf)  # (R,)
    gx = s_g[:, None] * ux[None, :]
    gy = s_g[:, None] * uy[None, :]                                     # (R, A)
    with np.errstate(invalid="ignore"):
        on_road = np.abs(gy - scene.road_y) < scene.road_half_width
    g_sem = np.where(on_road, SEMANTIC["road"], SEMANTIC["accumulated-snow"]).astype(np.uint32)
    g_rho = np.where(on_road, RHO_ROAD, RHO_GROUND_SNOW)
    for cx, cy, pr in scene.patches:  # loop over a few dozen patches, not over rays
        with np.errstate(invalid="ignore"):
            inside = (gx - cx) ** 2 + (gy - cy) ** 2 < pr * pr
        g_sem[inside] = SEMANTIC["terrain"]
        g_rho[inside] = RHO_TERRAIN
    t_g = np.broadcast_to((s_g / cos_e)[:, None], (R, A))
    hit_g = np.isfinite(t_g)
    t[hit_g] = t_g[hit_g]
    sem[hit_g] = g_sem[hit_g]
    rho[hit_g] = g_rho[hit_g]
    cosi[hit_g] = np.broadcast_to(np.abs(sin_e)[:, None], (R, A))[hit_g]

    n_prism = len(scene.boxes) + len(scene.cyls)
    if n_prism == 0:
        return RayHits(t, sem, rho, cosi, np.zeros((R, A), bool), t.copy(), sem.copy(), rho.copy(), cosi.copy())
    s_in, s_out, un = _prisms_2d(scene, ux, uy)                      # (A, P)
    z0 = np.concatenate([scene.boxes[:, 4], scene.cyls[:, 3]]) - height_m  # (P,) sensor frame
    z1 = np.concatenate([scene.boxes[:, 5], scene.cyls[:, 4]]) - height_m
    p_sem = np.concatenate([scene.box_sem, scene.cyl_sem])
    p_rho = np.concatenate([scene.box_rho, scene.cyl_rho])
    p_kap = np.concatenate([scene.box_kappa, scene.cyl_kappa])
    col, prim = np.nonzero(s_out > np.maximum(s_in, 0.0))          # (M,) pairs meeting in 2-D
    si, so, pu = s_in[col, prim], s_out[col, prim], un[col, prim]    # (M,)
    # Vertical slab: s where z0 <= s tan(e) <= z1, for every ring x pair -> (R, M).
    te = tan_e[:, None]
    a = z0[prim][None, :] / te
    bq = z1[prim][None, :] / te
    s_lo, s_hi = np.minimum(a, bq), np.maximum(a, bq)
    s_ent = np.maximum(np.maximum(si[None, :], s_lo), 0.0)
    s_ext = np.minimum(so[None, :], s_hi)
    hit = s_ext > s_ent                                              # (R, M)
    side = si[None, :] >= s_lo
    ci = np.where(side, cos_e[:, None] * pu[None, :], np.abs(sin_e)[:, None])
    tt = s_ent / cos_e[:, None]                                      # (R, M) 3-D range at entry
    kap = p_kap[prim]
    porous = kap > 0
    if porous.any():
        # Beer-Lambert canopy: free path ~ Exp(kappa); a beam that crosses the crown unhit
        # goes on to what lies behind. Leaf orientation random -> |cos| ~ U(0, 1).
        L = (s_ext - s_ent) / cos_e[:, None]
        depth = rng.exponential(1.0, size=hit.shape) / np.where(porous, kap, 1.0)[None, :]
        pm = np.broadcast_to(porous[None, :], hit.shape)
        hit = hit & (~pm | (depth < L))
        tt = np.where(pm, tt + depth, tt)
        ci = np.where(pm, rng.uniform(0.05, 1.0, size=hit.shape), ci)
    rr, mm = np.nonzero(hit)
    ray = rr * A + col[mm]                                           # flat ray index
    th = tt[rr, mm]
    cih = ci[rr, mm]
    pp = prim[mm]
    # First solid surface (ground + solid prisms), then the first surface of any kind.
    t2, sem2, rho2, cosi2 = t.copy(), sem.copy(), rho.copy(), cosi.copy()
    solid = kap[mm] == 0
    _zbuffer(t2, sem2, rho2, cosi2, ray[solid], th[solid], p_sem[pp[solid]], p_rho[pp[solid]], cih[solid])
    first_porous = np.zeros(R * A, bool)
    win = _zbuffer(t, sem, rho, cosi, ray, th, p_sem[pp], p_rho[pp], cih)
    first_porous[ray[win]] = kap[mm[win]] > 0
    return RayHits(t, sem, rho, np.clip(cosi, 0.0, 1.0), first_porous.reshape(R, A),
                   t2, sem2, rho2, np.clip(cosi2, 0.0, 1.0))


def _zbuffer(t, sem, rho, cosi, ray, th, hsem, hrho, hcos) -> np.ndarray:
    """Keep, per ray, the nearest of the candidate hits (in place); returns the winners' mask."""
    flat_t = t.reshape(-1)
    np.minimum.at(flat_t, ray, th)
    win = th <= flat_t[ray]
    sem.reshape(-1)[ray[win]] = hsem[win]
    rho.reshape(-1)[ray[win]] = hrho[win]
    cosi.reshape(-1)[ray[win]] = hcos[win]
    return win
