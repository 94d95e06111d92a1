//! The PP-Tac Console's scene renderer: the FR3 arm and the PP-Tac hand from the URDF, moving
//! with the joint states, and the four R-Tac domes coloured by their live indentation.
//!
//! One library for the browser (wasm32: WebGPU, falling back to WebGL2) and the server
//! (native offscreen: Vulkan or GL, [`HeadlessRenderer`]). The scene is built on the CPU as one
//! world-space triangle list ([`scene`], pure and unit-tested); [`gpu`] only uploads and draws it.
//!
//! Units: metres and radians in the scene, millimetres for indentation depth.

pub mod camera;
pub mod gpu;
#[cfg(not(target_arch = "wasm32"))]
mod headless;
pub mod mesh;
pub mod model;
pub mod scene;

pub use camera::{CameraParseError, OrbitCamera};
pub use gpu::GpuScene;
#[cfg(not(target_arch = "wasm32"))]
pub use headless::{HeadlessRenderer, MAX_SIDE, RenderError, render_png};
pub use model::{ModelError, RobotModel};
pub use scene::{
    DEPTH_COLOUR_SATURATES_MM, DepthMap, DomeProjection, DomeState, SENSOR_NAMES, Scene,
    SceneBuilder, SceneState, depth_colour,
};

pub use wgpu;
