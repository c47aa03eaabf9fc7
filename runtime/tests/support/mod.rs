//! Helpers shared by the runtime crate's integration tests.

pub mod fly_scene;
