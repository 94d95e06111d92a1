//! Sensing a simulated trial through the live lab's chain: the sim cameras render each
//! sensor's frame, the tactile pipeline reconstructs depth from it, and the slip network
//! decides on it, as in the live lab; the controller sees each reading one camera frame late.
//!
//! The experiment runner steps a trial faster than real time on its own thread, so the slip
//! network runs on that thread ([`SlipWorker::inline`]): a decision arrives one tick after its
//! frame, as the live worker's does, but whatever the machine's speed.

use std::collections::VecDeque;
use std::sync::Arc;

use pptac_devices::{Finger, LabClock, LabTime, TactileCamera};
use pptac_grasp::{TactileReading, TrialSensing};
use pptac_sim::{SimCamera, SimLab, WorldHandle};

use crate::compose::sim_sensor_model;
use crate::slip_worker::{SlipReadings, SlipWorker};
use crate::tactile::{TactileEstimate, TactilePipeline};

/// Frame rate of the sensing cameras, Hz: the OV9281's rate at 640x480 in the R-Tac.
pub const CAMERA_RATE_HZ: f64 = 120.0;

/// From a frame's capture to its reading reaching the controller, s: one frame period. The
/// OV9281 reads its rows out across the frame time at 120 fps and UVC hands a frame over only
/// once it is whole, so a reading is at least a frame old; this is that floor (USB transfer
/// and scheduling add to it on a real lab PC).
pub const CAMERA_LATENCY_S: f64 = 1.0 / CAMERA_RATE_HZ;

/// The sensing chain of one simulated lab, reused trial after trial (the sensor models and
/// the slip network are loaded once).
pub struct PipelineSensing {
    world: WorldHandle,
    optics: [Arc<pptac_sim::SensorOptics>; 4],
    clock: Arc<LabClock>,
    cameras: Vec<SimCamera>,
    pipelines: [TactilePipeline; 4],
    slip: SlipWorker,
    slip_readings: SlipReadings,
    estimates: [TactileEstimate; 4],
    /// Readings not yet delivered, with the lab time they were made.
    in_flight: VecDeque<(LabTime, TactileReading)>,
}

impl PipelineSensing {
    /// The chain of `lab`'s four sensors on their default (uncalibrated) models, with the
    /// committed slip network; the error says what could not be loaded. The pipelines
    /// reconstruct depth only: the controllers read d_tac and contact, never the normals.
    pub fn new(lab: &SimLab) -> Result<Self, String> {
        let mut pipelines: [TactilePipeline; 4] = Default::default();
        for finger in Finger::ALL {
            let model = sim_sensor_model(lab, finger)
                .map_err(|error| format!("sensor model of {finger}: {error}"))?;
            pipelines[finger.index()] = TactilePipeline::depth_only(model);
        }
        let mut sensing = Self {
            world: lab.world().clone(),
            optics: Finger::ALL.map(|finger| lab.optics(finger).clone()),
            clock: Arc::new(LabClock::stepped()),
            cameras: Vec::new(),
            pipelines,
            slip: SlipWorker::inline(pptac_slip::DEFAULT_THRESHOLD)?,
            slip_readings: SlipReadings::default(),
            estimates: Default::default(),
            in_flight: VecDeque::new(),
        };
        sensing.start_trial();
        Ok(sensing)
    }

    /// Starts over for a trial on the restarted world (its time back at 0): new cameras, and
    /// every reference, window and reading in flight forgotten, so that a trial senses the
    /// same whatever ran before it.
    pub fn start_trial(&mut self) {
        self.clock = Arc::new(LabClock::stepped());
        self.cameras = Finger::ALL
            .map(|finger| {
                SimCamera::new(
                    finger,
                    self.world.clone(),
                    self.clock.clone(),
                    self.optics[finger.index()].clone(),
                    CAMERA_RATE_HZ,
                )
            })
            .into();
        for pipeline in &mut self.pipelines {
            pipeline.retake_reference();
        }
        self.slip.restart();
        self.slip_readings = SlipReadings::default();
        self.estimates = Default::default();
        self.in_flight.clear();
    }

    /// Frames not given to the slip network (no contact, or a repeated image).
    pub fn skipped_slip_frames(&self) -> u64 {
        self.slip.skipped_frames
    }

    /// What the chain reads now, before the camera's latency.
    fn read_now(&mut self) -> Result<TactileReading, String> {
        for camera in &mut self.cameras {
            let sensor = camera.sensor();
            let frame = camera
                .latest_frame()
                .map_err(|error| format!("camera {sensor}: {error}"))?;
            if let Some(frame) = frame {
                let estimate = self.pipelines[sensor.index()].process(&frame);
                self.slip.post(&frame, estimate.contact);
                self.estimates[sensor.index()] = estimate;
            }
        }
        let decisions = self.slip.poll()?;
        let contact = self.estimates.map(|estimate| estimate.contact);
        self.slip_readings.update(decisions, contact);
        Ok(TactileReading {
            deformation_depth_mm: self.estimates.map(|estimate| estimate.deformation_depth_mm),
            p_slip: self.slip_readings.p_slip,
            slip: self.slip_readings.slip,
        })
    }
}

impl TrialSensing for PipelineSensing {
    fn sense(&mut self, _world: &WorldHandle, now: LabTime) -> Result<TactileReading, String> {
        self.clock.advance(now.0.saturating_sub(self.clock.now().0));
        let reading = self.read_now()?;
        self.in_flight.push_back((now, reading));
        let due = LabTime::from_secs_f64((now.as_secs_f64() - CAMERA_LATENCY_S).max(0.0));
        // Deliver the newest reading at least the latency old; nothing before the first one.
        while self.in_flight.len() > 1 && self.in_flight[1].0 <= due {
            self.in_flight.pop_front();
        }
        Ok(match self.in_flight.front() {
            Some((made, reading)) if *made <= due => *reading,
            _ => TactileReading::default(),
        })
    }
}
