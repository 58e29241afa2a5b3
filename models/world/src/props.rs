//! Roadside props: trees, poles, buildings and walls, placed along every road in
//! zones (town / rural / forest) that change with distance, never on a carriageway.

use crate::palette::Rgb;
use crate::shape::Shape;
use crate::world::{Footprint, Part, Prop, PropKind, World};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

const BUILDING_COLOURS: [Rgb; 8] = [
    [0.75, 0.70, 0.62],
    [0.62, 0.35, 0.28],
    [0.85, 0.82, 0.75],
    [0.45, 0.47, 0.52],
    [0.70, 0.60, 0.45],
    [0.55, 0.62, 0.66],
    [0.80, 0.75, 0.55],
    [0.40, 0.36, 0.34],
];

#[derive(Clone, Copy, PartialEq)]
enum Zone {
    Town,
    Rural,
    Forest,
}

/// Is a disc of radius `r` at (x, y) clear of every carriageway and shoulder (plus `margin`)?
fn clear_of_roads(world: &World, x: f64, y: f64, r: f64, margin: f64) -> bool {
    // The segment grid only knows points within a road's reach + a small margin, so
    // also probe the disc's rim.
    let probes = [(0.0, 0.0), (r, 0.0), (-r, 0.0), (0.0, r), (0.0, -r)];
    probes.iter().all(|&(ox, oy)| {
        world.nearby_roads(x + ox, y + oy).as_slice().iter().all(|rc| {
            let road = &world.roads[rc.road];
            let (re, le) = road.edges();
            let inside = rc.d > re - road.shoulder - margin && rc.d < le + road.shoulder + margin;
            let beyond_ends = rc.s <= 0.0 || rc.s >= road.length();
            !inside || beyond_ends
        })
    })
}

fn tree(x: f64, y: f64, rng: &mut ChaCha8Rng, autumn: bool) -> Prop {
    let trunk_h = rng.random_range(1.5..3.5);
    let crown_r = rng.random_range(1.4..3.2);
    let crown_rz = crown_r * rng.random_range(0.9..1.6);
    let green: Rgb = if autumn && rng.random_bool(0.4) {
        [rng.random_range(0.55..0.75), rng.random_range(0.35..0.5), 0.12]
    } else {
        [rng.random_range(0.12..0.25), rng.random_range(0.32..0.5), rng.random_range(0.1..0.2)]
    };
    Prop {
        kind: PropKind::Tree,
        parts: vec![
            Part {
                shape: Shape::Cylinder { x, y, r: rng.random_range(0.15..0.35), z0: 0.0, z1: trunk_h + crown_rz * 0.5 },
                colour: [0.35, 0.25, 0.17],
                windows: false,
            },
            Part { shape: Shape::Ellipsoid { c: [x, y, trunk_h + crown_rz], r: crown_r, rz: crown_rz }, colour: green, windows: false },
        ],
        footprint: Footprint::Circle { x, y, r: 0.4 },
    }
}

fn pole(x: f64, y: f64) -> Prop {
    Prop {
        kind: PropKind::Pole,
        parts: vec![Part {
            shape: Shape::Cylinder { x, y, r: 0.13, z0: 0.0, z1: 7.0 },
            colour: [0.55, 0.55, 0.55],
            windows: false,
        }],
        footprint: Footprint::Circle { x, y, r: 0.2 },
    }
}

fn building(x: f64, y: f64, yaw: f64, hl: f64, hw: f64, h: f64, colour: Rgb) -> Prop {
    Prop {
        kind: PropKind::Building,
        parts: vec![Part { shape: Shape::Box { c: [x, y, h * 0.5], half: [hl, hw, h * 0.5], yaw }, colour, windows: true }],
        footprint: Footprint::Rect { x, y, hl, hw, yaw },
    }
}

fn wall(x: f64, y: f64, yaw: f64, hl: f64, h: f64, colour: Rgb) -> Prop {
    Prop {
        kind: PropKind::Wall,
        parts: vec![Part { shape: Shape::Box { c: [x, y, h * 0.5], half: [hl, 0.2, h * 0.5], yaw }, colour, windows: false }],
        footprint: Footprint::Rect { x, y, hl, hw: 0.2, yaw },
    }
}

/// Place props along every road of `world`.
pub fn place_props(world: &World, rng: &mut ChaCha8Rng) -> Vec<Prop> {
    let autumn = rng.random_bool(0.3);
    let zone_seed: u64 = rng.random();
    let mut props = Vec::new();
    for road in &world.roads {
        let zone_at = |s: f64| {
            let v = crate::noise::value2(s, road.id as f64 * 97.0, 400.0, zone_seed);
            if v < 0.33 {
                Zone::Town
            } else if v < 0.7 {
                Zone::Rural
            } else {
                Zone::Forest
            }
        };
        for side in [-1.0f64, 1.0] {
            let edge = if side < 0.0 { road.edges().0 } else { road.edges().1 };
            let base = edge.abs() + road.shoulder;
            // Street lamps: a regular rhythm, on one side.
            if side > 0.0 {
                let mut s = rng.random_range(5.0..30.0);
                while s < road.length() {
                    if zone_at(s) != Zone::Forest {
                        let (x, y) = road.point_at(s, side * (base + 1.0));
                        if clear_of_roads(world, x, y, 0.2, 0.5) {
                            props.push(pole(x, y));
                        }
                    }
                    s += 32.0;
                }
            }
            let mut s = rng.random_range(0.0..10.0);
            while s < road.length() {
                let zone = zone_at(s);
                let heading = road.sample(s).heading;
                match zone {
                    Zone::Town if rng.random_bool(0.8) => {
                        let hl = rng.random_range(4.0..12.0);
                        let hw = rng.random_range(4.0..8.0);
                        let off = base + rng.random_range(3.0..8.0) + hw;
                        let (x, y) = road.point_at(s + hl, side * off);
                        let h = rng.random_range(4.0..22.0);
                        let colour = BUILDING_COLOURS[rng.random_range(0..BUILDING_COLOURS.len())];
                        if clear_of_roads(world, x, y, (hl * hl + hw * hw).sqrt(), 1.0) {
                            props.push(building(x, y, heading, hl, hw, h, colour));
                        }
                        s += 2.0 * hl + rng.random_range(2.0..10.0);
                    }
                    Zone::Rural if rng.random_bool(0.12) => {
                        let hl = rng.random_range(10.0..30.0);
                        let (x, y) = road.point_at(s + hl, side * (base + 2.0));
                        let colour = BUILDING_COLOURS[rng.random_range(0..BUILDING_COLOURS.len())];
                        // Walls only along straight-ish stretches, where a box fits the road.
                        let bend = dw_data::clip::wrap_angle(road.sample(s + 2.0 * hl).heading - heading).abs();
                        if bend < 0.05 && clear_of_roads(world, x, y, hl, 0.5) {
                            props.push(wall(x, y, heading, hl, rng.random_range(1.0..2.5), colour));
                        }
                        s += 2.0 * hl + 5.0;
                    }
                    _ => {
                        let dense = zone == Zone::Forest;
                        let n = if dense { rng.random_range(1..4) } else { rng.random_range(0..2) };
                        for _ in 0..n {
                            let off = base + rng.random_range(2.5..if dense { 30.0 } else { 18.0 });
                            let (x, y) = road.point_at(s + rng.random_range(0.0..6.0), side * off);
                            if clear_of_roads(world, x, y, 3.2, 0.5) {
                                props.push(tree(x, y, rng, autumn));
                            }
                        }
                        s += if dense { rng.random_range(3.0..7.0) } else { rng.random_range(6.0..20.0) };
                    }
                }
            }
        }
    }
    props
}
