//! Road geometry: the ego's route as a lane-centre path (lines and circular arcs, by arc
//! length) and the road pieces around it (straight and curved two-lane roads, 4-way junctions)
//! with their cross-section: lanes, markings, kerbs, sidewalks.

use std::f64::consts::{FRAC_PI_2, PI};

/// Half the road width (two 3.5 m lanes).
pub const HALF_ROAD: f64 = 3.5;
/// The ego's lane centre, right of the road centreline.
pub const LANE_OFFSET: f64 = 1.75;
/// Height of kerbs and sidewalks.
pub const RAISE: f64 = 0.15;
pub const KERB_OUT: f64 = HALF_ROAD + 0.3;
pub const WALK_OUT: f64 = KERB_OUT + 3.0;
/// Half the side of a junction's square (the road half width plus the corner kerb radius).
pub const JUNCTION_HALF: f64 = 11.0;
const CORNER_RADIUS: f64 = JUNCTION_HALF - HALF_ROAD;
/// Markings: dash period and length of the centre line, line half width.
const DASH_PERIOD: f64 = 9.0;
const DASH_LEN: f64 = 3.0;
const LINE_HALF: f64 = 0.075;
const EDGE_LINE: f64 = HALF_ROAD - 0.3;

/// What the ground is at a point.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Surface {
    Road,
    Marking,
    Kerb,
    Sidewalk,
    Grass,
}

impl Surface {
    /// Kerbs and sidewalks are raised by [`RAISE`].
    pub fn raised(self) -> bool {
        matches!(self, Surface::Kerb | Surface::Sidewalk)
    }

    /// Lanes and their markings: what a vehicle may drive on.
    pub fn drivable(self) -> bool {
        matches!(self, Surface::Road | Surface::Marking)
    }

    fn priority(self) -> u8 {
        match self {
            Surface::Road | Surface::Marking => 3,
            Surface::Kerb => 2,
            Surface::Sidewalk => 1,
            Surface::Grass => 0,
        }
    }
}

pub(crate) fn wrap_angle(a: f64) -> f64 {
    let mut a = a % (2.0 * PI);
    if a > PI {
        a -= 2.0 * PI;
    } else if a <= -PI {
        a += 2.0 * PI;
    }
    a
}

/// A pose on a path: position, heading, curvature, speed cap of the segment.
#[derive(Debug, Clone, Copy)]
pub(crate) struct PathPose {
    pub x: f64,
    pub y: f64,
    pub h: f64,
    pub k: f64,
    pub cap: f64,
}

/// One piece of the lane-centre path: constant curvature `k` (0 = line) over `len` metres.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Seg {
    pub x: f64,
    pub y: f64,
    pub h: f64,
    pub k: f64,
    pub len: f64,
    pub s0: f64,
    /// Speed limit on this segment (m/s), infinite when none.
    pub cap: f64,
}

impl Seg {
    fn at(&self, ds: f64) -> (f64, f64, f64) {
        if self.k.abs() < 1e-12 {
            (
                self.x + ds * self.h.cos(),
                self.y + ds * self.h.sin(),
                self.h,
            )
        } else {
            let h1 = self.h + self.k * ds;
            (
                self.x + (h1.sin() - self.h.sin()) / self.k,
                self.y - (h1.cos() - self.h.cos()) / self.k,
                h1,
            )
        }
    }

    /// Arc length (within the segment, clamped unless `open_start` / `open_end`) of the point
    /// closest to (px, py).
    fn closest(&self, px: f64, py: f64, open_start: bool, open_end: bool) -> f64 {
        let ds = if self.k.abs() < 1e-12 {
            (px - self.x) * self.h.cos() + (py - self.y) * self.h.sin()
        } else {
            let r = 1.0 / self.k;
            let (cx, cy) = (self.x - r * self.h.sin(), self.y + r * self.h.cos());
            let phi0 = (self.y - cy).atan2(self.x - cx);
            let phi = (py - cy).atan2(px - cx);
            wrap_angle(phi - phi0) / self.k
        };
        let lo = if open_start { f64::NEG_INFINITY } else { 0.0 };
        let hi = if open_end { f64::INFINITY } else { self.len };
        ds.clamp(lo, hi)
    }
}

/// The lane-centre path, by arc length from its start. Extends as straight lines beyond both
/// ends (the first and last segments are lines).
#[derive(Debug, Clone)]
pub(crate) struct Path {
    pub segs: Vec<Seg>,
}

impl Path {
    pub fn new(x: f64, y: f64, h: f64) -> Self {
        Self {
            segs: vec![Seg {
                x,
                y,
                h,
                k: 0.0,
                len: 0.0,
                s0: 0.0,
                cap: f64::INFINITY,
            }],
        }
    }

    pub fn len(&self) -> f64 {
        let last = self.segs.last().unwrap();
        last.s0 + last.len
    }

    /// End pose (x, y, heading).
    pub fn end(&self) -> (f64, f64, f64) {
        let last = self.segs.last().unwrap();
        last.at(last.len)
    }

    pub fn push(&mut self, k: f64, len: f64, cap: f64) {
        let (x, y, h) = self.end();
        let s0 = self.len();
        if self.segs.len() == 1 && self.segs[0].len == 0.0 {
            self.segs.clear();
        }
        self.segs.push(Seg {
            x,
            y,
            h,
            k,
            len,
            s0,
            cap,
        });
    }

    fn seg_index(&self, s: f64) -> usize {
        self.segs
            .iter()
            .position(|g| s < g.s0 + g.len)
            .unwrap_or(self.segs.len() - 1)
    }

    pub fn pose(&self, s: f64) -> PathPose {
        let g = &self.segs[self.seg_index(s)];
        let (x, y, h) = g.at(s - g.s0);
        let inside = s >= g.s0 && s <= g.s0 + g.len;
        PathPose {
            x,
            y,
            h,
            k: if inside { g.k } else { 0.0 },
            cap: if inside { g.cap } else { f64::INFINITY },
        }
    }

    /// Arc length of the path point closest to (px, py) over the whole path (a route never
    /// comes back near itself, so the nearest segment is the one the point is along).
    pub fn project_any(&self, px: f64, py: f64) -> f64 {
        let n = self.segs.len();
        let mut best = (f64::INFINITY, 0.0);
        for (i, g) in self.segs.iter().enumerate() {
            let ds = g.closest(px, py, i == 0, i == n - 1);
            let (x, y, _) = g.at(ds);
            let d2 = (x - px).powi(2) + (y - py).powi(2);
            if d2 < best.0 {
                best = (d2, g.s0 + ds);
            }
        }
        best.1
    }

    /// Arc length of the path point closest to (px, py), searched near `guess`.
    pub fn project(&self, px: f64, py: f64, guess: f64) -> f64 {
        let n = self.segs.len();
        let mut best = (f64::INFINITY, guess);
        for (i, g) in self.segs.iter().enumerate() {
            if g.s0 + g.len < guess - 15.0 || g.s0 > guess + 25.0 {
                continue;
            }
            let ds = g.closest(px, py, i == 0, i == n - 1);
            let (x, y, _) = g.at(ds);
            let d2 = (x - px).powi(2) + (y - py).powi(2);
            if d2 < best.0 {
                best = (d2, g.s0 + ds);
            }
        }
        best.1
    }
}

/// A piece of road around which the ground is classified.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Piece {
    /// Centreline from (x, y) along heading h (c, s: its cosine and sine).
    Straight {
        x: f64,
        y: f64,
        h: f64,
        len: f64,
        c: f64,
        s: f64,
    },
    /// Centreline arc of radius r around (cx, cy), starting at polar angle phi0 and turning
    /// `sweep` radians left (sign = +1) or right (sign = -1).
    Curve {
        cx: f64,
        cy: f64,
        r: f64,
        phi0: f64,
        sweep: f64,
        sign: f64,
    },
    /// A 4-way junction square centred at (x, y), one axis along h.
    Junction {
        x: f64,
        y: f64,
        h: f64,
        c: f64,
        s: f64,
    },
}

impl Piece {
    pub fn straight(x: f64, y: f64, h: f64, len: f64) -> Self {
        Piece::Straight {
            x,
            y,
            h,
            len,
            c: h.cos(),
            s: h.sin(),
        }
    }

    pub fn junction(x: f64, y: f64, h: f64) -> Self {
        Piece::Junction {
            x,
            y,
            h,
            c: h.cos(),
            s: h.sin(),
        }
    }

    /// Distance along the centreline from the piece start and signed offset left of it of
    /// (px, py), for a straight or curved piece that covers the point (None for junctions).
    fn local(&self, px: f64, py: f64) -> Option<(f64, f64)> {
        match *self {
            Piece::Straight {
                x, y, len, c, s, ..
            } => {
                let (dx, dy) = (px - x, py - y);
                let along = dx * c + dy * s;
                (0.0..=len)
                    .contains(&along)
                    .then_some((along, -dx * s + dy * c))
            }
            Piece::Curve {
                cx,
                cy,
                r,
                phi0,
                sweep,
                sign,
            } => {
                let (dx, dy) = (px - cx, py - cy);
                let rho = (dx * dx + dy * dy).sqrt();
                if (rho - r).abs() > WALK_OUT {
                    return None;
                }
                let a = wrap_angle(dy.atan2(dx) - phi0) * sign;
                (0.0..=sweep)
                    .contains(&a)
                    .then_some((a * r, sign * (r - rho)))
            }
            Piece::Junction { .. } => None,
        }
    }

    /// The ground surface at (px, py) by this piece, None outside it (or on its grass).
    pub fn surface(&self, px: f64, py: f64) -> Option<Surface> {
        match *self {
            Piece::Straight { .. } | Piece::Curve { .. } => {
                let (along, d) = self.local(px, py)?;
                cross_section(along, d)
            }
            Piece::Junction { x, y, c, s, .. } => {
                let (dx, dy) = (px - x, py - y);
                let a = (dx * c + dy * s).abs();
                let b = (-dx * s + dy * c).abs();
                if a > JUNCTION_HALF || b > JUNCTION_HALF {
                    return None;
                }
                if a <= HALF_ROAD || b <= HALF_ROAD {
                    return Some(Surface::Road);
                }
                let dc = (JUNCTION_HALF - a).hypot(JUNCTION_HALF - b);
                if dc >= CORNER_RADIUS {
                    Some(Surface::Road)
                } else if dc >= CORNER_RADIUS - (KERB_OUT - HALF_ROAD) {
                    Some(Surface::Kerb)
                } else if dc >= CORNER_RADIUS - (WALK_OUT - HALF_ROAD) {
                    Some(Surface::Sidewalk)
                } else {
                    None
                }
            }
        }
    }

    /// World position and road heading of the point `along` metres from the piece start and `d`
    /// metres left of its centreline (straight and curved pieces; a junction's centre frame).
    pub fn local_to_world(&self, along: f64, d: f64) -> (f64, f64, f64) {
        match *self {
            Piece::Straight { x, y, h, .. } | Piece::Junction { x, y, h, .. } => {
                let (c, s) = (h.cos(), h.sin());
                (x + along * c - d * s, y + along * s + d * c, h)
            }
            Piece::Curve {
                cx,
                cy,
                r,
                phi0,
                sign,
                ..
            } => {
                let a = phi0 + sign * along / r;
                let rad = r - sign * d;
                (cx + rad * a.cos(), cy + rad * a.sin(), a + sign * FRAC_PI_2)
            }
        }
    }

    /// Centreline length (0 for junctions).
    pub fn length(&self) -> f64 {
        match *self {
            Piece::Straight { len, .. } => len,
            Piece::Curve { r, sweep, .. } => r * sweep,
            Piece::Junction { .. } => 0.0,
        }
    }

    /// Axis-aligned bounds (min x, min y, max x, max y) of everything this piece classifies.
    pub fn bounds(&self) -> [f64; 4] {
        let mut b = [
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        ];
        let mut add = |x: f64, y: f64, m: f64| {
            b[0] = b[0].min(x - m);
            b[1] = b[1].min(y - m);
            b[2] = b[2].max(x + m);
            b[3] = b[3].max(y + m);
        };
        match *self {
            Piece::Junction { x, y, .. } => add(x, y, JUNCTION_HALF * 1.5),
            Piece::Straight { .. } | Piece::Curve { .. } => {
                let len = self.length();
                let n = 16;
                let m = match *self {
                    Piece::Curve { r, sweep, .. } => {
                        WALK_OUT + 1.0 + r * (1.0 - (sweep / (2.0 * n as f64)).cos())
                    }
                    _ => WALK_OUT + 1.0,
                };
                for i in 0..=n {
                    let (x, y, _) = self.local_to_world(len * i as f64 / n as f64, 0.0);
                    add(x, y, m);
                }
            }
        }
        b
    }
}

/// The road cross-section at `along` metres from a piece start, `d` metres left of centre.
fn cross_section(along: f64, d: f64) -> Option<Surface> {
    let a = d.abs();
    if a <= HALF_ROAD {
        let dash = along.rem_euclid(DASH_PERIOD) < DASH_LEN;
        if (a <= LINE_HALF && dash) || (a - EDGE_LINE).abs() <= LINE_HALF {
            Some(Surface::Marking)
        } else {
            Some(Surface::Road)
        }
    } else if a <= KERB_OUT {
        Some(Surface::Kerb)
    } else if a <= WALK_OUT {
        Some(Surface::Sidewalk)
    } else {
        None
    }
}

/// Road pieces with their bounds, for classifying ground points.
#[derive(Debug, Clone, Default)]
pub(crate) struct Roads {
    pub pieces: Vec<(Piece, [f64; 4])>,
    /// Per piece, the first piece of the run of straight and curved pieces that continue one
    /// another (one road, so one pair of lanes).
    roads: Vec<usize>,
}

impl Roads {
    pub fn add(&mut self, p: Piece) {
        let i = self.pieces.len();
        let road = match (self.pieces.last(), p) {
            (_, Piece::Junction { .. }) | (None, _) | (Some((Piece::Junction { .. }, _)), _) => i,
            (Some((prev, _)), _) => {
                let (x0, y0, h0) = prev.local_to_world(prev.length(), 0.0);
                let (x1, y1, h1) = p.local_to_world(0.0, 0.0);
                let joined = (x0 - x1).hypot(y0 - y1) < 1e-6 && wrap_angle(h0 - h1).abs() < 1e-6;
                if joined {
                    self.roads[i - 1]
                } else {
                    i
                }
            }
        };
        self.pieces.push((p, p.bounds()));
        self.roads.push(road);
    }

    /// The highest-priority surface over all pieces at (x, y); grass outside every road.
    pub fn surface(&self, x: f64, y: f64) -> Surface {
        surface_of(self.pieces.iter(), x, y)
    }

    /// The lanes containing (x, y): `2 * road + side` (side 1 left of the centreline) on
    /// straight and curved pieces; a junction's square has no lanes.
    pub fn lanes(&self, x: f64, y: f64) -> Vec<usize> {
        let mut lanes: Vec<usize> = self
            .near(x, y)
            .filter_map(|(i, p)| {
                let (_, d) = p.local(x, y)?;
                (d.abs() <= HALF_ROAD).then_some(2 * self.roads[i] + usize::from(d > 0.0))
            })
            .collect();
        lanes.dedup();
        lanes
    }

    /// The legal driving directions (headings, rad) of the lanes containing (x, y): a piece's
    /// right lane runs along it, its left lane against it (none inside a junction's square).
    pub fn lane_headings(&self, x: f64, y: f64) -> Vec<f64> {
        self.near(x, y)
            .filter_map(|(_, p)| {
                let (along, d) = p.local(x, y)?;
                let (_, _, h) = p.local_to_world(along, 0.0);
                (d.abs() <= HALF_ROAD).then_some(if d > 0.0 { wrap_angle(h + PI) } else { h })
            })
            .collect()
    }

    /// Whether (x, y) is on the road surface of a junction.
    pub fn in_junction(&self, x: f64, y: f64) -> bool {
        self.near(x, y).any(|(_, p)| {
            matches!(p, Piece::Junction { .. }) && p.surface(x, y).is_some_and(Surface::drivable)
        })
    }

    /// The pieces (with their index) whose bounds hold (x, y).
    fn near(&self, x: f64, y: f64) -> impl Iterator<Item = (usize, &Piece)> {
        self.pieces
            .iter()
            .enumerate()
            .filter(move |(_, (_, b))| x >= b[0] && y >= b[1] && x <= b[2] && y <= b[3])
            .map(|(i, (p, _))| (i, p))
    }
}

pub(crate) fn surface_of<'a>(
    pieces: impl Iterator<Item = &'a (Piece, [f64; 4])>,
    x: f64,
    y: f64,
) -> Surface {
    let mut best = Surface::Grass;
    for (p, b) in pieces {
        if x < b[0] || y < b[1] || x > b[2] || y > b[3] {
            continue;
        }
        if let Some(s) = p.surface(x, y) {
            if s.priority() > best.priority() {
                best = s;
                if best.priority() == 3 {
                    break;
                }
            }
        }
    }
    best
}
