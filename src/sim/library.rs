//! The library of worlds built into the binary: buildings the robot was not
//! tuned on, each a world file (`docs/world-format.md`) in `src/sim/worlds/`
//! embedded with `include_str!`, plus the default world under the name
//! `default`.
//!
//! Owns the names and the lookup (`fusemapd sim --world NAME|FILE`,
//! `fusemapd bench sim --worlds …`). The worlds themselves are data: each
//! file opens with a comment saying what it is for and how large it is, and
//! `docs/world-format.md` lists them. A world is never changed to make the
//! robot pass it. Nothing here measures a world or reads a clock.

use std::path::Path;

use super::world::{World, WorldError, DEFAULT_WORLD_SOURCE, DEFAULT_WORLD_TOML};

/// Every library world: its name and its file's text, in the order tables
/// list them.
pub const LIBRARY: &[(&str, &str)] = &[
    ("default", DEFAULT_WORLD_TOML),
    (
        "long-corridor-open",
        include_str!("worlds/long-corridor-open.toml"),
    ),
    (
        "featureless-corridor",
        include_str!("worlds/featureless-corridor.toml"),
    ),
    ("hall-pillars", include_str!("worlds/hall-pillars.toml")),
    ("offices", include_str!("worlds/offices.toml")),
    ("ring", include_str!("worlds/ring.toml")),
    ("dead-end-glass", include_str!("worlds/dead-end-glass.toml")),
    ("dead-end-wall", include_str!("worlds/dead-end-wall.toml")),
    ("opening-right", include_str!("worlds/opening-right.toml")),
    ("narrow", include_str!("worlds/narrow.toml")),
    ("t-junction", include_str!("worlds/t-junction.toml")),
    ("people", include_str!("worlds/people.toml")),
];

/// What a library world's errors call it.
fn source_of(name: &str) -> String {
    if name == "default" {
        DEFAULT_WORLD_SOURCE.to_string()
    } else {
        format!("<library world {name}: src/sim/worlds/{name}.toml>")
    }
}

impl World {
    /// The names of the library's worlds, in library order.
    pub fn library_names() -> impl Iterator<Item = &'static str> {
        LIBRARY.iter().map(|(n, _)| *n)
    }

    /// Every library world, parsed and validated, with its name, in library
    /// order. An error names the world's file (a library world that does not
    /// parse is a bug the tests catch).
    pub fn library() -> Result<Vec<(&'static str, World)>, WorldError> {
        LIBRARY
            .iter()
            .map(|(name, text)| Ok((*name, World::from_toml_str(text, &source_of(name))?)))
            .collect()
    }

    /// The library world called `name`, or `None` when there is none.
    pub fn from_library(name: &str) -> Option<Result<World, WorldError>> {
        LIBRARY
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(n, text)| World::from_toml_str(text, &source_of(n)))
    }

    /// A library world by name, otherwise a world file by path. A name that
    /// is neither is refused with the library's names listed.
    pub fn by_name_or_path(s: &str) -> Result<World, WorldError> {
        if let Some(w) = World::from_library(s) {
            return w;
        }
        let path = Path::new(s);
        if path.exists() {
            return World::load(path);
        }
        Err(WorldError {
            source: s.to_string(),
            key: None,
            message: format!(
                "neither a library world nor a world file; the library has: {}",
                World::library_names().collect::<Vec<_>>().join(", ")
            ),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn library_names_are_unique_and_each_is_found_by_name() {
        let names: Vec<_> = World::library_names().collect();
        let mut sorted = names.clone();
        sorted.sort_unstable();
        sorted.dedup();
        assert_eq!(sorted.len(), names.len(), "{names:?}");
        for n in names {
            assert!(World::from_library(n).is_some(), "{n}");
        }
        assert!(World::from_library("no-such-world").is_none());
    }

    #[test]
    fn default_in_the_library_is_the_default_world() {
        let lib = World::by_name_or_path("default").expect("default parses");
        assert_eq!(lib, World::default_world().expect("default parses"));
    }

    #[test]
    fn unknown_name_that_is_no_file_lists_the_library() {
        let e = World::by_name_or_path("no-such-world").expect_err("neither");
        assert_eq!(e.source, "no-such-world");
        assert!(
            e.message.contains("ring") && e.message.contains("offices"),
            "{e}"
        );
    }

    #[test]
    fn a_path_is_loaded_as_a_file() {
        let dir = std::env::temp_dir().join(format!("fusemap-sim-lib-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("tmp");
        let p = dir.join("box.toml");
        std::fs::write(
            &p,
            "[start]\nx_m = 1\ny_m = 1\n[[polyline]]\nclosed = true\npoints = [[0, 0], [2, 0], [2, 2], [0, 2]]\n",
        )
        .expect("write");
        let w = World::by_name_or_path(&p.display().to_string()).expect("a file");
        assert_eq!(w.surfaces().len(), 4);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
