//! The simulated robot's world: what is where, and what the sensors make of it.
//!
//! Owns the world description ([`world`]: the file format of
//! `docs/world-format.md`, its validation, and the embedded default world of
//! the paper's experiments) and the physics the mock devices measure through
//! ([`physics`]: laser and sonar ray casts with materials, specular sonar,
//! noise, moving people, collisions). The HAL's mock base and mock laser ask
//! it for ranges through `fusemap_hal::world::RangeWorld`; it never talks to
//! them, never does I/O beyond [`World::load`] reading a world file, and never
//! advances a clock (it reads the one it is given). [`library`] holds the
//! built-in worlds (`src/sim/worlds/`) and finds one by name; [`score`]
//! measures a map's precision and recall against the world.

pub mod library;
pub mod physics;
pub mod reach;
pub mod score;
pub mod world;

pub use library::LIBRARY;
pub use physics::{Side, SimConfig, SimConfigError, SimWorld, SIDE_WALL_MAX_M};
pub use reach::FloodReach;
pub use world::{Material, Person, Solid, Surface, World, WorldError, DEFAULT_WORLD_TOML};

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::hal::clock::Clock;
    use crate::hal::sample::{Pose2, Stamp};

    /// The Magellan Pro's radius (40.6 cm diameter).
    const ROBOT_RADIUS_M: f64 = 0.203;

    struct Frozen;
    impl Clock for Frozen {
        fn now(&self) -> Stamp {
            Stamp::ZERO
        }
    }

    fn default_sim() -> SimWorld {
        let w = World::default_world().expect("the embedded world parses");
        SimWorld::new(w, SimConfig::default(), Arc::new(Frozen)).expect("default config")
    }

    fn reachable(sim: &SimWorld, from: (f64, f64), radius_m: f64, step_m: f64) -> FloodReach {
        FloodReach::of(sim, from, radius_m, step_m)
    }

    #[test]
    fn default_world_parses_with_glass_and_low_obstacles() {
        let w = World::default_world().expect("parses");
        let count = |m: Material| w.surfaces().iter().filter(|s| s.material == m).count();
        assert!(count(Material::Wall) > 10);
        assert!(count(Material::Glass) >= 1);
        assert!(count(Material::Low) >= 4);
        assert!(!w.solids().is_empty());
    }

    #[test]
    fn default_world_walls_are_closed() {
        let w = World::default_world().expect("parses");
        assert!(w.open_ends().is_empty(), "open ends: {:?}", w.open_ends());
    }

    #[test]
    fn default_world_start_is_free_with_the_right_wall_at_0_8_m() {
        let sim = default_sim();
        let start = sim.world().start();
        assert!(!sim.collides(&start, ROBOT_RADIUS_M));
        let right = sim
            .distance_to_wall_on_side_m(&start, Side::Right)
            .expect("a wall on the right");
        assert!((right - 0.8).abs() < 0.05, "{right}");
        // The laser sees that wall; the robot has room ahead.
        let r = sim
            .laser_true_range_m(
                (start.x_m, start.y_m),
                start.theta_rad - std::f64::consts::FRAC_PI_2,
                30.0,
            )
            .expect("wall");
        assert!((r - 0.8).abs() < 0.05, "{r}");
        assert!(sim.clearance_m(start.x_m, start.y_m) > 0.6);
    }

    #[test]
    fn default_world_is_closed_and_its_doorway_is_a_0_9_m_door() {
        let sim = default_sim();
        let s = sim.world().start();
        // The robot itself cannot leave: no gap in the outline.
        let robot = reachable(&sim, (s.x_m, s.y_m), ROBOT_RADIUS_M, 0.05);
        assert!(!robot.escaped, "the robot can leave the world");
        // The robot reaches the lab room through the doorway and the glass
        // door, not the vestibule behind the glass.
        assert!(robot.has(10.5, -2.0), "lab room");
        assert!(robot.has(24.0, 1.1), "before the glass door");
        assert!(!robot.has(26.5, 1.1), "behind the glass door");
        // A disc of 0.86 m passes the doorway, one of 0.94 m does not: the
        // door is 0.9 m wide (a real door, not one widened for a follower).
        let fits = reachable(&sim, (s.x_m, s.y_m), 0.43, 0.02);
        assert!(fits.has(10.2, -0.6), "just inside the doorway");
        let wide = reachable(&sim, (s.x_m, s.y_m), 0.47, 0.02);
        assert!(!wide.escaped);
        assert!(!wide.has(10.2, -0.6) && !wide.has(10.5, -2.0), "lab room");
        assert!(wide.has(24.0, 1.1), "the corridor is wider");
    }

    #[test]
    fn default_world_magellan_ring_at_start_hears_the_side_wall_but_not_along_it() {
        use crate::hal::rflex::SonarLayout;
        let sim = default_sim();
        let layout = SonarLayout::magellan_pro();
        let start = sim.world().start();
        let half = 15f64.to_radians();
        let read = |yaw_deg: f64| {
            let k = layout
                .poses
                .iter()
                .position(|p| (p.theta_rad - yaw_deg.to_radians()).abs() < 1e-6)
                .expect("a transducer at that yaw");
            sim.sonar_true_range_m(&start.compose(&layout.poses[k]), half, layout.max_range_m)
        };
        // Straight at the right wall: 0.8 m from the centre, 0.2 m ring radius.
        let right = read(-90.0).expect("right wall");
        assert!((right - 0.6).abs() < 0.01, "{right}");
        // Straight back at the west end wall.
        let back = read(180.0).expect("end wall");
        assert!((back - 1.8).abs() < 0.01, "{back}");
        // Straight ahead along the corridor: the side walls are grazing and
        // the glass door is 23 m away, beyond the 5 m echo window.
        assert_eq!(read(0.0), None);
        // 67.5° off the right wall's normal: only the rays within 60° of
        // the normal echo, the steepest (37° below the heading) first, so
        // it reads 1.2 m where the wall is 0.72 m from the transducer.
        let slant = read(-22.5).expect("slant echo");
        let height = 0.8 - 0.2 * 22.5f64.to_radians().sin();
        assert!(
            (slant - height / 37f64.to_radians().sin()).abs() < 1e-6,
            "{slant}"
        );
    }

    #[test]
    fn default_world_shows_the_glass_door_and_tables_to_the_sonar_only() {
        let sim = default_sim();
        // Facing the glass door from 1 m: the laser reads the vestibule's far
        // wall at x = 28, the sonar the glass at x = 25.
        let at = Pose2::new(24.0, 1.1, 0.0);
        let l = sim
            .laser_true_range_m((at.x_m, at.y_m), 0.0, 80.0)
            .expect("far wall");
        assert!((l - 4.0).abs() < 1e-6, "{l}");
        let s = sim
            .sonar_true_range_m(&at, 15f64.to_radians(), 10.0)
            .expect("glass");
        assert!((s - 1.0).abs() < 0.01, "{s}");
        // From the room's south side, facing north at the first table.
        let below = Pose2::new(8.8, -5.4, std::f64::consts::FRAC_PI_2);
        let l = sim
            .laser_true_range_m((below.x_m, below.y_m), below.theta_rad, 80.0)
            .expect("wall");
        assert!((l - 5.2).abs() < 1e-6, "laser sees the north wall: {l}");
        let s = sim
            .sonar_true_range_m(&below, 15f64.to_radians(), 10.0)
            .expect("table");
        assert!((s - 1.4).abs() < 0.01, "sonar hears the table: {s}");
    }
}
