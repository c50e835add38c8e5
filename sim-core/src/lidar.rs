//! The 360-beam LiDAR as Webots models the LDS-01, and the paper's 4-sector reduction
//! (SPEC §3).
//!
//! Two computations of the sectors exist and are bit-identical (the property tests check it
//! on random layouts, noise on and off):
//! - [`Lidar::scan`] casts every beam against every shape (the full scan, for plots);
//! - [`Lidar::sectors`] is the hot path. Saturation at 0.5 m means only geometry within the
//!   *cull radius* of the LiDAR can change a sector, so it skips every shape farther than
//!   that and casts only the beams whose directions can hit the shapes that are left.
//!
//! Equality with noise on needs two things. The noise of a beam is a pure function of
//! (episode noise seed, step, robot, beam) — a counter-based generator — so skipping a beam
//! does not shift the noise of the others (the unit Gaussian is rand_distr's ziggurat drawn
//! from a SplitMix64 stream started at the beam's hash). And the sample is clamped to
//! |n| < [`NOISE_BOUND`] = 5.8, so a hit farther than `saturation + noise_std · NOISE_BOUND`
//! can never read under the saturation. The clamp moves probability mass below 1e-8:
//! invisible at σ = 1.5 cm.

use parry2d::query::{Ray, RayCast};
use parry2d::shape::{Ball, HalfSpace};
use std::f32::consts::PI;

use crate::config::LidarConfig;
use crate::geometry::Vec2;

/// Number of sectors the scan is reduced to (Sensor1…Sensor4).
pub const SECTORS: usize = 4;

/// Upper bound on |n| for the unit Gaussian sample used as beam noise (see the module doc).
pub const NOISE_BOUND: f32 = 5.8;

/// Outward unit normals of the arena walls (+x, +y, −x, −y) with their world bearings (rad).
const WALL_NORMALS: [(Vec2, f32); 4] = [
    (Vec2::new(1.0, 0.0), 0.0),
    (Vec2::new(0.0, 1.0), 0.5 * PI),
    (Vec2::new(-1.0, 0.0), PI),
    (Vec2::new(0.0, -1.0), -0.5 * PI),
];

/// A circle in the world frame: centre (m), radius (m). Obstacles and robot bodies.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Circle {
    /// World-frame centre (m).
    pub centre: Vec2,
    /// Radius (m).
    pub radius: f32,
}

/// What makes one scan's noise reproducible: the episode's noise seed, the step index k
/// and the robot index.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct NoiseKey {
    /// Drawn once per episode from the environment's RNG.
    pub seed: u64,
    /// Step index k within the episode (0 = the reset scan).
    pub step: u32,
    /// Robot index within the world.
    pub robot: u32,
}

/// Where the LiDAR is and what it can see, for one scan.
#[derive(Clone, Copy, Debug)]
pub struct ScanInput<'a> {
    /// World-frame LiDAR origin (m).
    pub origin: Vec2,
    /// Robot heading (rad); the body-frame beam angles are rotated by it.
    pub heading: f32,
    /// `heading.sin_cos()`, computed once by the caller.
    pub heading_sin_cos: (f32, f32),
    /// Every circle the beams can hit (obstacles, other robots' bodies).
    pub circles: &'a [Circle],
    /// Index into `circles` of the scanning robot's own body, skipped.
    pub own_body: Option<usize>,
    /// Half the side of the arena (m); its walls are hit from inside.
    pub arena_half_size: f32,
    /// Noise key of this scan.
    pub noise: NoiseKey,
}

/// A LiDAR: its beam table, its ranges and the scratch space of the culled scan.
#[derive(Clone, Debug)]
pub struct Lidar {
    cfg: LidarConfig,
    /// Body-frame unit direction of each beam, in Webots' order.
    directions: Vec<Vec2>,
    /// Angle between neighbouring beams (rad).
    beam_step: f32,
    /// Only shapes nearer than this (m) can change a sector.
    cull_radius: f32,
    /// Per-beam nearest hit (m) of the culled scan; +∞ between scans.
    nearest: Vec<f32>,
    /// Beams whose `nearest` was written during the current scan.
    touched: Vec<u32>,
    /// Sector index (0–3) of each beam.
    sector_of: Vec<u8>,
}

#[inline]
pub(crate) fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The hash of one scan's noise key; beams are hashed on top of it.
#[inline]
fn scan_hash(key: NoiseKey) -> u64 {
    splitmix(key.seed ^ splitmix(((key.step as u64) << 32) | key.robot as u64))
}

/// The unit Gaussian noise sample of one beam; |result| < [`NOISE_BOUND`].
#[inline]
pub fn beam_noise(key: NoiseKey, beam: usize) -> f32 {
    noise_from_hash(scan_hash(key), beam)
}

/// A SplitMix64 stream started at one beam's hash: the source its Gaussian is drawn from.
struct BeamStream(u64);

impl rand::TryRng for BeamStream {
    type Error = std::convert::Infallible;

    #[inline]
    fn try_next_u64(&mut self) -> Result<u64, Self::Error> {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        Ok(splitmix(self.0))
    }

    #[inline]
    fn try_next_u32(&mut self) -> Result<u32, Self::Error> {
        Ok((self.try_next_u64()? >> 32) as u32)
    }

    fn try_fill_bytes(&mut self, dst: &mut [u8]) -> Result<(), Self::Error> {
        for chunk in dst.chunks_mut(8) {
            let bytes = self.try_next_u64()?.to_le_bytes();
            chunk.copy_from_slice(&bytes[..chunk.len()]);
        }
        Ok(())
    }
}

/// The largest |n| a beam's unit sample may take: the ziggurat's draw is clamped here,
/// just inside [`NOISE_BOUND`].
const NOISE_CLAMP: f32 = NOISE_BOUND - 0.01;

#[inline(always)]
fn noise_from_hash(scan: u64, beam: usize) -> f32 {
    use rand_distr::Distribution;
    let n: f32 = rand_distr::StandardNormal.sample(&mut BeamStream(scan ^ beam as u64));
    n.clamp(-NOISE_CLAMP, NOISE_CLAMP)
}

impl Lidar {
    /// A LiDAR for `cfg` (validated by [`crate::WorldConfig::validate`]).
    pub fn new(cfg: &LidarConfig) -> Self {
        let beam_step = 2.0 * PI / cfg.beams as f32;
        let directions = (0..cfg.beams)
            .map(|j| {
                let phi = Self::beam_angle_with(beam_step, j);
                Vec2::new(phi.cos(), phi.sin())
            })
            .collect();
        Self {
            cfg: cfg.clone(),
            directions,
            beam_step,
            cull_radius: cfg.saturation + cfg.noise_std * NOISE_BOUND + 1e-4,
            nearest: vec![f32::INFINITY; cfg.beams],
            touched: Vec::with_capacity(cfg.beams),
            sector_of: (0..cfg.beams)
                .map(|j| (j * SECTORS / cfg.beams) as u8)
                .collect(),
        }
    }

    fn beam_angle_with(beam_step: f32, j: usize) -> f32 {
        PI - (j as f32 + 0.5) * beam_step
    }

    /// Body-frame angle of beam `j` (rad): φj = π − (j + 0.5)·2π/beams — beam 0 is just left
    /// of straight back and the order runs clockwise seen from above (Webots' order).
    pub fn beam_angle(&self, j: usize) -> f32 {
        Self::beam_angle_with(self.beam_step, j)
    }

    /// Number of beams.
    pub fn beams(&self) -> usize {
        self.cfg.beams
    }

    /// The config this LiDAR was built from.
    pub fn config(&self) -> &LidarConfig {
        &self.cfg
    }

    /// Distance (m) from the LiDAR origin beyond which no shape can change a sector.
    pub fn cull_radius(&self) -> f32 {
        self.cull_radius
    }

    #[inline(always)]
    fn world_direction(&self, j: usize, sin_cos: (f32, f32)) -> Vec2 {
        let (s, c) = sin_cos;
        let d = self.directions[j];
        Vec2::new(c * d.x - s * d.y, s * d.x + c * d.y)
    }

    /// First-hit distance (m) along a world-frame ray against one circle (solid: a ray that
    /// starts inside hits at 0).
    #[inline(always)]
    fn cast_circle(origin: Vec2, dir: Vec2, circle: &Circle) -> f32 {
        Ball::new(circle.radius)
            .cast_local_ray(&Ray::new(origin - circle.centre, dir), f32::MAX, true)
            .unwrap_or(f32::INFINITY)
    }

    /// Distance (m) along a world-frame ray to one arena wall, the line through
    /// `normal · half` with outward unit `normal` (+∞ when the ray points away from it).
    #[inline(always)]
    fn cast_wall(origin: Vec2, dir: Vec2, normal: Vec2, half: f32) -> f32 {
        HalfSpace::new(normal)
            .cast_local_ray(&Ray::new(origin - normal * half, dir), f32::MAX, false)
            .unwrap_or(f32::INFINITY)
    }

    /// Distance (m) from inside the arena to its boundary along a world-frame ray: the
    /// nearest of the four walls.
    #[inline]
    fn cast_walls(origin: Vec2, dir: Vec2, half: f32) -> f32 {
        WALL_NORMALS.iter().fold(f32::INFINITY, |d, &(n, _)| {
            d.min(Self::cast_wall(origin, dir, n, half))
        })
    }

    /// The reading of a beam whose first hit is `distance` m away: +∞ outside
    /// [min_range, max_range], otherwise the distance plus noise, clipped back into the range.
    /// `scan` is [`scan_hash`] of the scan's noise key.
    #[inline(always)]
    fn reading(&self, distance: f32, scan: u64, j: usize) -> f32 {
        let (lo, hi) = (self.cfg.min_range, self.cfg.max_range);
        if !(lo..=hi).contains(&distance) {
            return f32::INFINITY;
        }
        if self.cfg.noise_std > 0.0 {
            (distance + self.cfg.noise_std * noise_from_hash(scan, j)).clamp(lo, hi)
        } else {
            distance
        }
    }

    /// The full scan: every beam's reading (m, or +∞), in beam order, into `out`
    /// (length = number of beams).
    pub fn scan(&self, input: &ScanInput<'_>, out: &mut [f32]) {
        assert_eq!(out.len(), self.cfg.beams, "scan buffer length");
        let sc = input.heading_sin_cos;
        let scan = scan_hash(input.noise);
        for (j, slot) in out.iter_mut().enumerate() {
            let dir = self.world_direction(j, sc);
            let mut d = Self::cast_walls(input.origin, dir, input.arena_half_size);
            for (i, circle) in input.circles.iter().enumerate() {
                if Some(i) != input.own_body {
                    d = d.min(Self::cast_circle(input.origin, dir, circle));
                }
            }
            *slot = self.reading(d, scan, j);
        }
    }

    /// Section 2.1's reduction: saturate each reading at `saturation` (+∞ included), then take
    /// the minimum over each quarter of the beams. Sensor1 = rear-left, Sensor2 = front-left,
    /// Sensor3 = front-right, Sensor4 = rear-right.
    pub fn reduce(&self, readings: &[f32]) -> [f32; SECTORS] {
        let per = self.cfg.beams / SECTORS;
        let mut sectors = [self.cfg.saturation; SECTORS];
        for (j, &r) in readings.iter().enumerate() {
            let s = &mut sectors[j / per];
            *s = s.min(r);
        }
        sectors
    }

    /// Calls `f` with each beam index whose body-frame angle lies within `half_width` rad of
    /// `bearing` rad (with a one-beam margin on each side).
    #[inline]
    fn for_beams_around(&self, bearing: f32, half_width: f32, mut f: impl FnMut(usize)) {
        let n = self.cfg.beams as i64;
        let lo = ((PI - (bearing + half_width)) / self.beam_step - 0.5).floor() as i64 - 1;
        let hi = ((PI - (bearing - half_width)) / self.beam_step - 0.5).ceil() as i64 + 1;
        if hi - lo + 1 >= n {
            (0..self.cfg.beams).for_each(f);
            return;
        }
        // The range is shorter than a full turn: at most two runs once wrapped into [0, n).
        let start = lo.rem_euclid(n);
        let end = start + (hi - lo); // inclusive, < start + n
        if end < n {
            (start as usize..end as usize + 1).for_each(f);
        } else {
            (start as usize..n as usize).for_each(&mut f);
            (0..(end - n) as usize + 1).for_each(f);
        }
    }

    #[inline(always)]
    fn record(nearest: &mut [f32], touched: &mut Vec<u32>, j: usize, d: f32) {
        let slot = &mut nearest[j];
        if d < *slot {
            if slot.is_infinite() {
                touched.push(j as u32);
            }
            *slot = d;
        }
    }

    /// The four sectors (m, each in [min_range, saturation]) by the culled computation;
    /// bit-identical to `reduce(scan(..))`.
    pub fn sectors(&mut self, input: &ScanInput<'_>) -> [f32; SECTORS] {
        let sc = input.heading_sin_cos;
        let r_cull = self.cull_radius;
        let o = input.origin;
        let mut nearest = std::mem::take(&mut self.nearest);
        let mut touched = std::mem::take(&mut self.touched);

        for (i, circle) in input.circles.iter().enumerate() {
            if Some(i) == input.own_body {
                continue;
            }
            let rel = circle.centre - o;
            let reach = r_cull + circle.radius;
            let c2 = rel.length_squared();
            if c2 >= reach * reach {
                continue;
            }
            let c = c2.sqrt();
            let half_width = if c <= circle.radius {
                PI
            } else {
                (circle.radius / c).asin()
            };
            let bearing = rel.y.atan2(rel.x) - input.heading;
            self.for_beams_around(crate::geometry::wrap_angle(bearing), half_width, |j| {
                let d = Self::cast_circle(o, self.world_direction(j, sc), circle);
                Self::record(&mut nearest, &mut touched, j, d);
            });
        }

        let half = input.arena_half_size;
        for (normal, bearing) in WALL_NORMALS {
            let h = half - normal.dot(o);
            if h >= r_cull {
                continue;
            }
            let half_width = if h <= 0.0 { PI } else { (h / r_cull).acos() };
            let bearing = crate::geometry::wrap_angle(bearing - input.heading);
            self.for_beams_around(bearing, half_width, |j| {
                let d = Self::cast_wall(o, self.world_direction(j, sc), normal, half);
                Self::record(&mut nearest, &mut touched, j, d);
            });
        }

        let mut sectors = [self.cfg.saturation; SECTORS];
        let scan = scan_hash(input.noise);
        // Noise moves a reading by less than σ·NOISE_BOUND, so a beam whose hit is farther
        // than that beyond its sector's current minimum cannot lower it and needs no draw.
        // Reading each sector's nearest beam first makes that bound tight at once.
        let reach = self.cfg.noise_std * NOISE_BOUND;
        let mut nearest_beam = [usize::MAX; SECTORS];
        for &j in &touched {
            let j = j as usize;
            let b = &mut nearest_beam[self.sector_of[j] as usize];
            if *b == usize::MAX || nearest[j] < nearest[*b] {
                *b = j;
            }
        }
        for (s, &j) in sectors.iter_mut().zip(&nearest_beam) {
            if j != usize::MAX {
                *s = s.min(self.reading(nearest[j], scan, j));
            }
        }
        for &j in &touched {
            let j = j as usize;
            let d = nearest[j];
            nearest[j] = f32::INFINITY;
            let sector = self.sector_of[j] as usize;
            let s = &mut sectors[sector];
            if d - reach >= *s || j == nearest_beam[sector] {
                continue;
            }
            *s = s.min(self.reading(d, scan, j));
        }
        touched.clear();
        self.nearest = nearest;
        self.touched = touched;
        sectors
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lidar(noise: f32) -> Lidar {
        Lidar::new(&LidarConfig {
            noise_std: noise,
            ..LidarConfig::default()
        })
    }

    fn input(origin: Vec2, heading: f32, circles: &[Circle]) -> ScanInput<'_> {
        ScanInput {
            origin,
            heading,
            heading_sin_cos: heading.sin_cos(),
            circles,
            own_body: None,
            arena_half_size: 4.0,
            noise: NoiseKey {
                seed: 7,
                step: 3,
                robot: 0,
            },
        }
    }

    #[test]
    fn beam_order_is_webots_clockwise_from_the_rear() {
        let l = lidar(0.0);
        assert!((l.beam_angle(0) - (PI - PI / 360.0)).abs() < 1e-6); // just left of straight back
        assert!((l.beam_angle(90) - (PI / 2.0 - PI / 360.0)).abs() < 1e-5); // ≈ left
        assert!((l.beam_angle(180) + PI / 360.0).abs() < 1e-5); // ≈ front (just right of it)
        assert!((l.beam_angle(270) + (PI / 2.0 + PI / 360.0)).abs() < 1e-5); // ≈ right
    }

    #[test]
    fn distances_to_walls_are_closed_form() {
        let l = lidar(0.0);
        let mut out = vec![0.0; 360];
        // At (1, 0) facing +x: beam 179/180 straddle straight ahead; wall x = 4 is 3 m ahead.
        l.scan(&input(Vec2::new(1.0, 0.0), 0.0, &[]), &mut out);
        let phi = l.beam_angle(180);
        assert!((out[180] - 3.0 / phi.cos()).abs() < 1e-4, "{}", out[180]);
        // Straight back (beam 0, angle ≈ π): wall x = −4 is 5 m away → beyond max range.
        assert!(out[0].is_infinite());
        // Left (beam 90): wall y = 4 at 4 m → beyond 3.5 m → +∞; move closer.
        l.scan(&input(Vec2::new(0.0, 2.0), 0.0, &[]), &mut out);
        let phi = l.beam_angle(90);
        assert!((out[90] - 2.0 / phi.sin()).abs() < 1e-4, "{}", out[90]);
    }

    #[test]
    fn distances_to_circles_in_each_sector_are_closed_form() {
        let l = lidar(0.0);
        let mut out = vec![0.0; 360];
        // A circle of radius 0.2 whose centre is 0.5 m along each beam's own direction:
        // the beam through the centre hits at exactly 0.3 m.
        for j in [45usize, 135, 225, 315] {
            let phi = l.beam_angle(j);
            for heading in [0.0, 1.0, -2.5] {
                let dir = Vec2::new((phi + heading).cos(), (phi + heading).sin());
                let circles = [Circle {
                    centre: dir * 0.5,
                    radius: 0.2,
                }];
                l.scan(&input(Vec2::ZERO, heading, &circles), &mut out);
                assert!(
                    (out[j] - 0.3).abs() < 1e-5,
                    "beam {j} heading {heading}: {}",
                    out[j]
                );
                let sectors = l.reduce(&out);
                let hit_sector = j / 90;
                for (i, s) in sectors.iter().enumerate() {
                    if i == hit_sector {
                        assert!((s - 0.3).abs() < 1e-5);
                    } else {
                        assert_eq!(*s, 0.5, "sector {i} for beam {j}");
                    }
                }
            }
        }
    }

    #[test]
    fn readings_outside_the_range_are_infinite_and_near_objects_still_block() {
        let l = lidar(0.0);
        let mut out = vec![0.0; 360];
        // A circle 0.15 m ahead (surface at 0.05 m) hides a farther one: the beam reads +∞.
        let ahead = Vec2::new(l.beam_angle(180).cos(), l.beam_angle(180).sin());
        let circles = [
            Circle {
                centre: ahead * 0.15,
                radius: 0.1,
            },
            Circle {
                centre: ahead * 1.0,
                radius: 0.2,
            },
        ];
        l.scan(&input(Vec2::ZERO, 0.0, &circles), &mut out);
        assert!(out[180].is_infinite());
        assert_eq!(l.reduce(&out)[2], 0.5);
    }

    #[test]
    fn noise_is_seeded_bounded_and_clipped() {
        let l = lidar(0.015);
        let mut a = vec![0.0; 360];
        let mut b = vec![0.0; 360];
        let inp = input(Vec2::new(3.5, 0.0), 0.0, &[]);
        l.scan(&inp, &mut a);
        l.scan(&inp, &mut b);
        assert_eq!(a, b);
        let exact = 0.5 / l.beam_angle(180).cos();
        assert!((a[180] - exact).abs() < 0.015 * NOISE_BOUND && a[180] != exact);
        let mut max = 0.0f32;
        for beam in 0..200_000 {
            let n = beam_noise(
                NoiseKey {
                    seed: 1,
                    step: beam as u32 / 360,
                    robot: 0,
                },
                beam % 360,
            );
            max = max.max(n.abs());
        }
        assert!(max < NOISE_BOUND && max > 4.0, "{max}");
        // Statistics of the sample: mean ≈ 0, variance ≈ 1.
        let xs: Vec<f32> = (0..100_000)
            .map(|j| {
                beam_noise(
                    NoiseKey {
                        seed: 9,
                        step: 0,
                        robot: 1,
                    },
                    j,
                )
            })
            .collect();
        let mean = xs.iter().sum::<f32>() / xs.len() as f32;
        let var = xs.iter().map(|x| (x - mean) * (x - mean)).sum::<f32>() / xs.len() as f32;
        assert!(
            mean.abs() < 0.02 && (var - 1.0).abs() < 0.03,
            "{mean} {var}"
        );
    }

    #[test]
    fn culled_sectors_equal_the_full_scan_on_a_crowded_layout() {
        let mut l = lidar(0.015);
        let circles = [
            Circle {
                centre: Vec2::new(3.6, 3.55),
                radius: 0.2,
            },
            Circle {
                centre: Vec2::new(3.2, 3.9),
                radius: 0.105,
            },
        ];
        let mut out = vec![0.0; 360];
        for k in 0..50 {
            let mut inp = input(Vec2::new(3.75, 3.6), k as f32 * 0.37, &circles);
            inp.noise.step = k;
            l.scan(&inp, &mut out);
            assert_eq!(l.sectors(&inp), l.reduce(&out));
        }
    }
}
