//! Moving traffic in closed form.
//!
//! Each lane has a flow speed v; its vehicles keep their order and move as
//! `s(t) = s0 + v t + A sin(w t + phi)` (modulo the lane length). The
//! sinusoidal term makes individual speeds vary; its amplitude is bounded by
//! half the clearance to each neighbour, so vehicles in a lane never touch and
//! never reverse. Because positions are a closed-form function of time, any
//! process can compute frame f without simulating frames 0..f.

use crate::objects::{ObjectClass, sample_color, sample_size, sample_vehicle_class};
use crate::rng::SimRng;
use rand::Rng;

/// Bumper-to-bumper clearance kept between neighbours at all times, metres.
const MIN_CLEARANCE: f64 = 2.0;
/// Extra gap at spawn beyond the minimum clearance, metres.
const SPAWN_GAP: f64 = 3.0;

/// One vehicle of a lane's traffic.
#[derive(Debug, Clone, PartialEq)]
pub struct LaneVehicle {
    pub class: ObjectClass,
    pub size: [f64; 3],
    pub color: [u8; 3],
    /// Position along the lane at t = 0, metres.
    pub s0: f64,
    /// Amplitude (m), angular frequency (rad/s) and phase of the speed variation.
    pub amplitude: f64,
    pub omega: f64,
    pub phase: f64,
}

impl LaneVehicle {
    /// Position along the lane (unwrapped) and speed at time `t`.
    pub fn state(&self, flow_speed: f64, t: f64) -> (f64, f64) {
        let arg = self.omega * t + self.phase;
        (
            self.s0 + flow_speed * t + self.amplitude * arg.sin(),
            flow_speed + self.amplitude * self.omega * arg.cos(),
        )
    }
}

/// Space a lane must leave free for an agent vehicle: centre at t = 0 and length.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reserved {
    pub s0: f64,
    pub length: f64,
}

/// Traffic of one lane.
#[derive(Debug, Clone, PartialEq)]
pub struct LaneTraffic {
    pub flow_speed: f64,
    pub vehicles: Vec<LaneVehicle>,
}

/// Fills a lane of `length` metres with vehicles at `density` per km, leaving
/// the `reserved` slots free (agents moving at `flow_speed`).
pub fn populate_lane(
    rng: &mut SimRng,
    length: f64,
    density_per_km: f64,
    flow_speed: f64,
    reserved: &[Reserved],
) -> LaneTraffic {
    let mut vehicles = Vec::new();
    if density_per_km > 0.0 {
        let mean_spacing = 1000.0 / density_per_km;
        // `cursor` is where the next vehicle's rear bumper may start.
        let mut cursor = rng.random_range(0.0..mean_spacing.min(length));
        loop {
            let class = sample_vehicle_class(rng);
            let size = sample_size(rng, class);
            let color = sample_color(rng, class);
            let half = size[0] / 2.0;
            let s = cursor + half;
            let blocked = reserved
                .iter()
                .any(|r| circular_distance(r.s0, s, length) < half + r.length / 2.0 + MIN_CLEARANCE + SPAWN_GAP);
            let wraps_into_first = vehicles
                .first()
                .is_some_and(|f: &LaneVehicle| s + half + MIN_CLEARANCE + SPAWN_GAP > f.s0 - f.size[0] / 2.0 + length);
            if s + half > length || wraps_into_first {
                break;
            }
            if !blocked {
                vehicles.push(LaneVehicle {
                    class,
                    size,
                    color,
                    s0: s,
                    amplitude: 0.0,
                    omega: 2.0 * std::f64::consts::PI / rng.random_range(8.0..20.0),
                    phase: rng.random_range(0.0..2.0 * std::f64::consts::PI),
                });
            }
            // Exponential extra gap so the mean centre spacing is about `mean_spacing`.
            let extra_mean = (mean_spacing - 2.0 * half - MIN_CLEARANCE - SPAWN_GAP).max(0.5);
            let gap_draw = -rng.random::<f64>().max(1e-12).ln() * extra_mean;
            cursor = s + half + MIN_CLEARANCE + SPAWN_GAP + gap_draw;
        }
    }
    assign_amplitudes(&mut vehicles, length, flow_speed, reserved);
    LaneTraffic { flow_speed, vehicles }
}

/// Distance between two positions on a circular lane.
fn circular_distance(a: f64, b: f64, length: f64) -> f64 {
    let d = (a - b).rem_euclid(length);
    d.min(length - d)
}

/// Gives each vehicle the largest speed variation its neighbours allow.
fn assign_amplitudes(vehicles: &mut [LaneVehicle], length: f64, flow_speed: f64, reserved: &[Reserved]) {
    // Occupants around the ring: (centre, half length, index into vehicles or None for agents).
    let mut ring: Vec<(f64, f64, Option<usize>)> = vehicles
        .iter()
        .enumerate()
        .map(|(i, v)| (v.s0, v.size[0] / 2.0, Some(i)))
        .chain(reserved.iter().map(|r| (r.s0.rem_euclid(length), r.length / 2.0, None)))
        .collect();
    ring.sort_by(|a, b| a.0.total_cmp(&b.0));
    let n = ring.len();
    for k in 0..n {
        let Some(i) = ring[k].2 else { continue };
        let (s, half, _) = ring[k];
        let clearance = if n == 1 {
            length - 2.0 * half
        } else {
            let next = ring[(k + 1) % n];
            let prev = ring[(k + n - 1) % n];
            let front = (next.0 - s).rem_euclid(length) - next.1 - half;
            let back = (s - prev.0).rem_euclid(length) - prev.1 - half;
            front.min(back)
        };
        let v = &mut vehicles[i];
        let by_gap = ((clearance - MIN_CLEARANCE) / 2.0).max(0.0);
        // Never drive backwards: A w <= 0.8 v.
        let by_speed = 0.8 * flow_speed / v.omega;
        v.amplitude = by_gap.min(by_speed).min(4.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{Stream, stream_rng};

    #[test]
    fn neighbours_never_touch_and_never_reverse() {
        let length = 400.0;
        let reserved = [Reserved { s0: 120.0, length: 4.6 }];
        let traffic = populate_lane(&mut stream_rng(5, Stream::Lane(0)), length, 60.0, 9.0, &reserved);
        assert!(traffic.vehicles.len() > 10, "{} vehicles", traffic.vehicles.len());
        for step in 0..600 {
            let t = step as f64 * 0.1;
            let mut occ: Vec<(f64, f64)> = traffic
                .vehicles
                .iter()
                .map(|v| {
                    let (s, speed) = v.state(9.0, t);
                    assert!(speed >= 0.0, "vehicle reverses at t = {t}");
                    (s.rem_euclid(length), v.size[0] / 2.0)
                })
                .collect();
            occ.push(((120.0 + 9.0 * t).rem_euclid(length), 2.3));
            occ.sort_by(|a, b| a.0.total_cmp(&b.0));
            for k in 0..occ.len() {
                let (a, b) = (occ[k], occ[(k + 1) % occ.len()]);
                let gap = (b.0 - a.0).rem_euclid(length) - a.1 - b.1;
                assert!(gap >= MIN_CLEARANCE - 1e-9, "gap {gap} at t = {t}");
            }
        }
        assert!(traffic.vehicles.iter().any(|v| v.amplitude > 0.5), "speeds vary");
    }

    #[test]
    fn empty_lane_when_density_is_zero() {
        let t = populate_lane(&mut stream_rng(5, Stream::Lane(0)), 400.0, 0.0, 9.0, &[]);
        assert!(t.vehicles.is_empty());
    }
}
