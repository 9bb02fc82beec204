//! The simulated robot's world: what is where, and what the sensors make of it.
//!
//! Owns the world description ([`world`]: the file format of
//! `docs/world-format.md`, its validation, and the embedded default world of
//! the paper's experiments) and the physics the mock devices measure through
//! ([`physics`]: laser and sonar ray casts with materials, specular sonar,
//! noise, moving people, collisions). The HAL's mock base and mock laser ask
//! it for ranges through `fusemap_hal::world::RangeWorld`; it never talks to
//! them, never does I/O beyond [`World::load`] reading a world file, and never
//! advances a clock (it reads the one it is given).

pub mod world;

pub use world::{Material, Person, Solid, Surface, World, WorldError, DEFAULT_WORLD_TOML};
