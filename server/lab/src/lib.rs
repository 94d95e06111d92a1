//! The lab: what runs the hardware, below any request.
//!
//! * [`config`]: the lab file, which picks each device's backend (a simulated twin or a real
//!   driver) and the lab's parameters;
//! * [`compose`]: opens the devices the lab file names;
//! * [`capture`]: simulated cameras read on a thread of their own, as real drivers capture;
//! * [`tactile`]: frames in, depth, normals, d_tac, force and contact out;
//! * [`slip_worker`]: the slip network off the loop's thread;
//! * [`sim_sensing`]: a simulated trial sensed through the same cameras, pipeline and slip
//!   network (the experiment runner's `pipeline` sensing);
//! * [`control`]: the fixed-rate control loop on its own thread, and the handle the services
//!   talk to it through;
//! * [`hold`]: what the loop commands while no trial runs;
//! * [`realtime`]: real-time priority for the loop's thread, its workers below it.
//!
//! Nothing here waits on a client, and nothing here knows about HTTP or the data folder.

pub mod capture;
pub mod compose;
pub mod config;
pub mod control;
pub mod hold;
pub mod realtime;
pub mod sim_sensing;
pub mod slip_worker;
pub mod tactile;

pub use compose::{BuildError, Lab, build};
pub use config::LabConfig;
pub use control::{ActiveTrial, LabDevices, LoopCommand, LoopHandle, Published, TrialFinish};
pub use sim_sensing::PipelineSensing;
pub use tactile::{SensorModel, TactileEstimate, TactilePipeline};
