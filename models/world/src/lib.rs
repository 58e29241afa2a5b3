//! The bundled procedural driving world: a deterministic, seeded 3D world of roads,
//! junctions, roadside props and traffic, seen from the ego car's front camera.
//!
//! It is both the training data source and the ground truth: given a world seed, a
//! time and ANY ego path, [`Renderer`] draws exactly what the camera would see, and
//! [`World::collision`] / [`World::on_road`] judge the path.

pub mod bev;
pub mod collision;
pub mod grid;
pub mod noise;
pub mod palette;
pub mod policy;
pub mod props;
pub mod record;
pub mod render;
pub mod road;
pub mod shape;
pub mod traffic;
pub mod world;

pub use bev::{BevView, render_bev};
pub use collision::Collision;
pub use palette::Look;
pub use policy::{DriveSpec, Drive};
pub use record::{record_clip, render_path, FPS};
pub use render::{Camera, Renderer};
pub use world::{World, WorldConfig};
