//! Road networks: roads, lanes, junctions and what the ground is made of at a
//! point (asphalt, lane markings, parking strip, sidewalk, verge).
//!
//! All layouts are grids of axis-aligned straight roads; right-hand traffic.

use crate::scenario::Layout;

/// Width of one lane, metres.
pub const LANE_WIDTH: f64 = 3.5;
/// Width of the parking strip beside the outermost lane, metres.
pub const PARKING_WIDTH: f64 = 2.5;
/// Width of the sidewalk beyond the parking strip, metres.
pub const SIDEWALK_WIDTH: f64 = 3.0;

/// Which world axis a road runs along.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Axis {
    X,
    Y,
}

/// A straight two-way road.
#[derive(Debug, Clone, PartialEq)]
pub struct Road {
    /// Direction of the road.
    pub axis: Axis,
    /// The constant coordinate of its centreline (y for an X road, x for a Y road).
    pub offset: f64,
    /// Start and end along its axis, metres.
    pub from: f64,
    pub to: f64,
    /// Lanes in each direction.
    pub lanes_per_direction: u32,
}

impl Road {
    /// Half the asphalt width (edge of the outermost lane).
    pub fn half_width(&self) -> f64 {
        self.lanes_per_direction as f64 * LANE_WIDTH
    }

    /// Position of a world point in road coordinates: (along, left of centreline).
    pub fn local(&self, x: f64, y: f64) -> (f64, f64) {
        match self.axis {
            Axis::X => (x, y - self.offset),
            Axis::Y => (y, self.offset - x),
        }
    }

    /// World point of road coordinates (along, left).
    pub fn world(&self, along: f64, left: f64) -> [f64; 2] {
        match self.axis {
            Axis::X => [along, self.offset + left],
            Axis::Y => [self.offset - left, along],
        }
    }

    /// Heading of travel in the forward direction, radians.
    pub fn heading(&self) -> f64 {
        match self.axis {
            Axis::X => 0.0,
            Axis::Y => std::f64::consts::FRAC_PI_2,
        }
    }

    /// Axis-aligned rectangle covering the road out to `half_width` either side.
    pub fn footprint(&self, half_width: f64) -> Rect {
        let a = self.world(self.from, -half_width);
        let b = self.world(self.to, half_width);
        Rect::spanning(a, b)
    }
}

/// Axis-aligned rectangle in the world plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rect {
    pub min: [f64; 2],
    pub max: [f64; 2],
}

impl Rect {
    /// The rectangle with corners `a` and `b` (any order).
    pub fn spanning(a: [f64; 2], b: [f64; 2]) -> Rect {
        Rect {
            min: [a[0].min(b[0]), a[1].min(b[1])],
            max: [a[0].max(b[0]), a[1].max(b[1])],
        }
    }

    pub fn contains(&self, x: f64, y: f64) -> bool {
        x >= self.min[0] && x <= self.max[0] && y >= self.min[1] && y <= self.max[1]
    }

    /// Whether the two rectangles overlap (touching counts).
    pub fn overlaps(&self, o: &Rect) -> bool {
        self.min[0] <= o.max[0] && o.min[0] <= self.max[0] && self.min[1] <= o.max[1] && o.min[1] <= self.max[1]
    }

    /// Overlap of two rectangles, if any.
    pub fn intersection(&self, o: &Rect) -> Option<Rect> {
        let r = Rect {
            min: [self.min[0].max(o.min[0]), self.min[1].max(o.min[1])],
            max: [self.max[0].min(o.max[0]), self.max[1].min(o.max[1])],
        };
        (r.min[0] <= r.max[0] && r.min[1] <= r.max[1]).then_some(r)
    }

    /// The rectangle grown by `m` on every side.
    pub fn grown(&self, m: f64) -> Rect {
        Rect {
            min: [self.min[0] - m, self.min[1] - m],
            max: [self.max[0] + m, self.max[1] + m],
        }
    }
}

/// One lane: vehicles travel from `start` along `direction` for `length` metres.
#[derive(Debug, Clone, PartialEq)]
pub struct Lane {
    /// Road the lane belongs to.
    pub road: usize,
    /// Whether it runs in the road's forward direction.
    pub forward: bool,
    /// 0 = next to the centreline.
    pub index_in_direction: u32,
    /// World position at distance 0.
    pub start: [f64; 2],
    /// Unit direction of travel.
    pub direction: [f64; 2],
    /// Heading of travel, radians.
    pub heading: f64,
    length: f64,
}

impl Lane {
    /// Length of the lane, metres; positions wrap around modulo it.
    pub fn length(&self) -> f64 {
        self.length
    }

    /// World position at distance `s` (wrapped into the lane).
    pub fn point_at(&self, s: f64) -> [f64; 2] {
        let s = s.rem_euclid(self.length);
        [
            self.start[0] + self.direction[0] * s,
            self.start[1] + self.direction[1] * s,
        ]
    }
}

/// What the ground is made of at a point.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Surface {
    Asphalt,
    /// White lane marking (edge lines, dashed lane separators).
    WhiteMarking,
    /// Yellow centreline.
    YellowMarking,
    /// Parking strip beside the outermost lane.
    Parking,
    Sidewalk,
    /// Everything off the road: verge, plazas.
    Verge,
}

/// The roads of one layout with their lanes and junctions.
#[derive(Debug, Clone, PartialEq)]
pub struct RoadNetwork {
    roads: Vec<Road>,
    lanes: Vec<Lane>,
    junctions: Vec<Rect>,
    extent: Rect,
}

impl RoadNetwork {
    /// The network of a layout. Lanes are numbered road by road: for each road,
    /// first its forward lanes (+x or +y) from the centreline outwards, then its
    /// backward lanes from the centreline outwards.
    pub fn new(layout: Layout) -> RoadNetwork {
        let road = |axis, offset, half: f64, lanes| Road {
            axis,
            offset,
            from: -half,
            to: half,
            lanes_per_direction: lanes,
        };
        let (roads, extent) = match layout {
            Layout::Intersection => (
                vec![road(Axis::X, 0.0, 200.0, 2), road(Axis::Y, 0.0, 200.0, 2)],
                Rect::spanning([-150.0, -150.0], [150.0, 150.0]),
            ),
            Layout::Straight => (
                vec![road(Axis::X, 0.0, 300.0, 3)],
                Rect::spanning([-300.0, -60.0], [300.0, 60.0]),
            ),
            Layout::GridTown => {
                let mut r = Vec::new();
                for off in [-80.0, 0.0, 80.0] {
                    r.push(road(Axis::X, off, 160.0, 1));
                }
                for off in [-80.0, 0.0, 80.0] {
                    r.push(road(Axis::Y, off, 160.0, 1));
                }
                (r, Rect::spanning([-160.0, -160.0], [160.0, 160.0]))
            }
        };
        let mut lanes = Vec::new();
        for (ri, r) in roads.iter().enumerate() {
            let length = r.to - r.from;
            for forward in [true, false] {
                for k in 0..r.lanes_per_direction {
                    let lateral = (k as f64 + 0.5) * LANE_WIDTH;
                    let (start, end) = if forward {
                        (r.world(r.from, -lateral), r.world(r.to, -lateral))
                    } else {
                        (r.world(r.to, lateral), r.world(r.from, lateral))
                    };
                    let direction = [(end[0] - start[0]) / length, (end[1] - start[1]) / length];
                    lanes.push(Lane {
                        road: ri,
                        forward,
                        index_in_direction: k,
                        start,
                        direction,
                        heading: direction[1].atan2(direction[0]),
                        length,
                    });
                }
            }
        }
        let mut junctions = Vec::new();
        for (i, a) in roads.iter().enumerate() {
            for b in &roads[i + 1..] {
                if a.axis != b.axis
                    && let Some(j) = a.footprint(a.half_width()).intersection(&b.footprint(b.half_width()))
                {
                    junctions.push(j);
                }
            }
        }
        RoadNetwork {
            roads,
            lanes,
            junctions,
            extent,
        }
    }

    pub fn roads(&self) -> &[Road] {
        &self.roads
    }

    pub fn lanes(&self) -> &[Lane] {
        &self.lanes
    }

    /// Areas where roads cross.
    pub fn junctions(&self) -> &[Rect] {
        &self.junctions
    }

    /// Area in which buildings and roadside objects are placed.
    pub fn extent(&self) -> Rect {
        self.extent
    }

    /// Whether a point lies in a junction grown by `margin`.
    pub fn near_junction(&self, x: f64, y: f64, margin: f64) -> bool {
        self.junctions.iter().any(|j| j.grown(margin).contains(x, y))
    }

    /// Whether a rectangle touches any road's corridor (asphalt, parking strip
    /// and sidewalk) grown by `margin`.
    pub fn touches_corridor(&self, r: &Rect, margin: f64) -> bool {
        self.roads.iter().any(|road| {
            road.footprint(road.half_width() + PARKING_WIDTH + SIDEWALK_WIDTH + margin)
                .overlaps(r)
        })
    }

    /// The ground material at world point (x, y).
    pub fn surface_at(&self, x: f64, y: f64) -> Surface {
        if self.junctions.iter().any(|j| j.contains(x, y)) {
            return Surface::Asphalt;
        }
        let mut best = Surface::Verge;
        for road in &self.roads {
            let (along, left) = road.local(x, y);
            if along < road.from || along > road.to {
                continue;
            }
            let half = road.half_width();
            let d = left.abs();
            if d <= half {
                return road_marking(along, left, half, road.lanes_per_direction);
            } else if d <= half + PARKING_WIDTH {
                best = Surface::Parking;
            } else if d <= half + PARKING_WIDTH + SIDEWALK_WIDTH && best == Surface::Verge {
                best = Surface::Sidewalk;
            }
        }
        best
    }
}

/// Marking pattern across one road: double yellow centreline, dashed white lane
/// separators (3 m paint, 6 m gap), solid white edge lines.
fn road_marking(along: f64, left: f64, half: f64, lanes: u32) -> Surface {
    const LINE: f64 = 0.15;
    let d = left.abs();
    if (0.1..0.1 + LINE).contains(&d) {
        return Surface::YellowMarking;
    }
    if d >= half - 0.3 - LINE && d < half - 0.3 {
        return Surface::WhiteMarking;
    }
    for k in 1..lanes {
        let sep = k as f64 * LANE_WIDTH;
        if (d - sep).abs() < LINE / 2.0 && along.rem_euclid(9.0) < 3.0 {
            return Surface::WhiteMarking;
        }
    }
    Surface::Asphalt
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intersection_lanes_are_numbered_as_documented() {
        let n = RoadNetwork::new(Layout::Intersection);
        assert_eq!(n.lanes().len(), 8);
        assert_eq!(n.junctions().len(), 1);
        let l0 = &n.lanes()[0];
        assert_eq!(l0.direction, [1.0, 0.0]);
        assert!(
            (l0.start[1] + 1.75).abs() < 1e-12,
            "forward lane is right of centreline"
        );
        let l2 = &n.lanes()[2];
        assert_eq!(l2.direction, [-1.0, 0.0]);
        assert!((l2.start[1] - 1.75).abs() < 1e-12);
        let l4 = &n.lanes()[4];
        assert_eq!(l4.direction, [0.0, 1.0]);
        assert!((l4.start[0] - 1.75).abs() < 1e-12, "northbound drives on the east side");
        assert!((l4.heading - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert_eq!(RoadNetwork::new(Layout::Straight).lanes().len(), 6);
        let town = RoadNetwork::new(Layout::GridTown);
        assert_eq!(town.lanes().len(), 12);
        assert_eq!(town.junctions().len(), 9);
    }

    #[test]
    fn lanes_wrap_around() {
        let n = RoadNetwork::new(Layout::Intersection);
        let lane = &n.lanes()[0];
        let p = lane.point_at(lane.length() + 10.0);
        assert!((p[0] - (-190.0)).abs() < 1e-9);
    }

    #[test]
    fn surfaces_across_a_road() {
        let n = RoadNetwork::new(Layout::Intersection);
        assert_eq!(n.surface_at(50.0, 0.15), Surface::YellowMarking);
        assert_eq!(n.surface_at(50.0, -2.0), Surface::Asphalt);
        assert_eq!(n.surface_at(50.0, -6.6), Surface::WhiteMarking);
        assert_eq!(n.surface_at(50.0, -8.0), Surface::Parking);
        assert_eq!(n.surface_at(50.0, 11.0), Surface::Sidewalk);
        assert_eq!(n.surface_at(50.0, 30.0), Surface::Verge);
        assert_eq!(
            n.surface_at(1.0, 0.15),
            Surface::Asphalt,
            "no markings inside the junction"
        );
        // dashed separator at 3.5 m: paint for 3 m of every 9 m
        assert_eq!(n.surface_at(28.0, 3.5), Surface::WhiteMarking);
        assert_eq!(n.surface_at(35.0, 3.5), Surface::Asphalt);
    }
}
