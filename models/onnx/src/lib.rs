//! ONNX Runtime for the console's models (slip detector, diffusion policy).
//!
//! The runtime is a shared library loaded at run time (`ort`'s `load-dynamic`), found through
//! `ORT_DYLIB_PATH` ([`OnnxRuntime::from_env`]) or an explicit path ([`OnnxRuntime::load`]).
//! ONNX Runtime allows one library and one environment per process: the first successful load
//! is kept, later loads of the same file return it, and a load of another file is refused with
//! [`OnnxError::AlreadyLoaded`] rather than silently using the first one.
//!
//! Sessions ([`OnnxSession`]) are built with a fixed intra-op thread count and spin-waiting off
//! (on a shared 2-core machine spinning threads made inference several times slower), and
//! check their tensors' shapes against what the caller expects, so that a model of the wrong
//! shape is reported as [`OnnxError::ShapeMismatch`] when it is loaded, not as a runtime error
//! deep inside inference.

use parking_lot::Mutex;
use std::fmt;
use std::path::{Path, PathBuf};

use ort::session::Session;
use ort::value::{Tensor, TensorElementType, ValueType};

/// The environment variable naming the ONNX Runtime library file.
pub const ORT_DYLIB_ENV: &str = "ORT_DYLIB_PATH";

/// The ONNX Runtime minor version this build is made for (library `1.<this>.x` or newer).
pub const REQUIRED_ORT_MINOR_VERSION: u32 = ort::MINOR_VERSION;

/// Why a runtime, a model or an inference is unavailable.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum OnnxError {
    /// `ORT_DYLIB_PATH` is not set (or empty) and no explicit path was given.
    #[error(
        "ONNX Runtime library not configured: set {ORT_DYLIB_ENV} to the path of libonnxruntime.so.1.{REQUIRED_ORT_MINOR_VERSION}.x"
    )]
    LibraryPathUnset,
    /// The library file does not exist.
    #[error("ONNX Runtime library {path} does not exist")]
    LibraryMissing {
        /// The path that was tried.
        path: PathBuf,
    },
    /// The file exists but is not a loadable ONNX Runtime library.
    #[error("{path} is not a loadable ONNX Runtime library: {reason}")]
    NotOnnxRuntime {
        /// The path that was tried.
        path: PathBuf,
        /// What the loader said.
        reason: String,
    },
    /// The library is an ONNX Runtime of an older version than this build needs.
    #[error(
        "ONNX Runtime {path} is version {found}, this build needs 1.{REQUIRED_ORT_MINOR_VERSION}.x or newer"
    )]
    WrongVersion {
        /// The path that was tried.
        path: PathBuf,
        /// The version the library reports.
        found: String,
    },
    /// Another library file was loaded earlier in this process (one per process).
    #[error("ONNX Runtime already loaded from {loaded}; cannot also load {requested}")]
    AlreadyLoaded {
        /// The library in use.
        loaded: PathBuf,
        /// The library asked for now.
        requested: PathBuf,
    },
    /// The model file does not exist.
    #[error("model file {path} does not exist")]
    ModelMissing {
        /// The model path.
        path: PathBuf,
    },
    /// ONNX Runtime could not load the model (corrupt file, unsupported operator...).
    #[error("model {path} could not be loaded: {reason}")]
    ModelInvalid {
        /// The model path.
        path: PathBuf,
        /// What ONNX Runtime said.
        reason: String,
    },
    /// A model's tensor (declared or given) does not have the expected shape or type.
    #[error("{model}: tensor '{tensor}' is {found}, expected {expected}")]
    ShapeMismatch {
        /// The model (file name) concerned.
        model: String,
        /// The tensor's name (or its position, for a missing one).
        tensor: String,
        /// What was expected, e.g. `f32 [batch, 1, 96, 128]`.
        expected: String,
        /// What was found.
        found: String,
    },
    /// ONNX Runtime failed at run time.
    #[error("ONNX Runtime error while {context}: {reason}")]
    Runtime {
        /// What was being done.
        context: String,
        /// What ONNX Runtime said.
        reason: String,
    },
}

/// Result of this crate's operations.
pub type Result<T, E = OnnxError> = std::result::Result<T, E>;

fn runtime_error(context: &str) -> impl FnOnce(ort::Error<()>) -> OnnxError + '_ {
    move |error| OnnxError::Runtime {
        context: context.to_owned(),
        reason: error.to_string(),
    }
}

/// One dimension of a tensor shape: a fixed size or any size (a dynamic axis such as batch).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dim {
    /// Exactly this many elements.
    Fixed(usize),
    /// Any number of elements (a symbolic or dynamic axis).
    Any,
}

impl fmt::Display for Dim {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Dim::Fixed(size) => write!(f, "{size}"),
            Dim::Any => f.write_str("?"),
        }
    }
}

/// The element type and shape of a model's input or output.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorSpec {
    /// The tensor's name in the graph.
    pub name: String,
    /// Its element type as ONNX names it (`f32`, `u8`, ...), or the kind of a non-tensor value.
    pub element_type: String,
    /// Its dimensions; `None` when the value is not a tensor.
    pub shape: Option<Vec<Dim>>,
}

impl TensorSpec {
    fn from_outlet(name: &str, dtype: &ValueType) -> Self {
        match dtype {
            ValueType::Tensor { ty, shape, .. } => Self {
                name: name.to_owned(),
                element_type: ty.to_string(),
                shape: Some(
                    shape
                        .iter()
                        .map(|&size| usize::try_from(size).map_or(Dim::Any, Dim::Fixed))
                        .collect(),
                ),
            },
            other => Self {
                name: name.to_owned(),
                element_type: other.to_string(),
                shape: None,
            },
        }
    }

    /// Whether this is an f32 tensor whose dimensions agree with `expected` (a dynamic
    /// dimension in the model agrees only with [`Dim::Any`], so that a model with a fixed
    /// batch is refused by a caller that batches freely).
    pub fn matches_f32(&self, expected: &[Dim]) -> bool {
        self.element_type == TensorElementType::Float32.to_string()
            && self.shape.as_deref().is_some_and(|shape| {
                shape.len() == expected.len() && shape.iter().zip(expected).all(|(a, b)| a == b)
            })
    }
}

fn describe_f32(shape: &[Dim]) -> String {
    let dims: Vec<String> = shape.iter().map(Dim::to_string).collect();
    format!("f32 [{}]", dims.join(", "))
}

impl fmt::Display for TensorSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.shape {
            Some(shape) => {
                let dims: Vec<String> = shape.iter().map(Dim::to_string).collect();
                write!(f, "{} [{}]", self.element_type, dims.join(", "))
            }
            None => f.write_str(&self.element_type),
        }
    }
}

/// The CPU a benchmark ran on, so that figures from different machines are never compared
/// blind: its model name and the vector extensions ONNX Runtime's kernels choose from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CpuFeatures {
    /// The model name (`/proc/cpuinfo`), or `unknown`.
    pub model: String,
    /// Logical CPUs this process may run on.
    pub cpus: usize,
    /// The extensions present, of AVX2, FMA, F16C, AVX-VNNI, AVX-512F/BW/VNNI.
    pub extensions: Vec<&'static str>,
}

impl CpuFeatures {
    /// The CPU this process runs on.
    pub fn detect() -> Self {
        let model = std::fs::read_to_string("/proc/cpuinfo")
            .ok()
            .and_then(|text| {
                text.lines()
                    .find(|line| line.starts_with("model name"))
                    .and_then(|line| line.split_once(':'))
                    .map(|(_, name)| name.trim().to_owned())
            })
            .unwrap_or_else(|| "unknown".to_owned());
        Self {
            model,
            cpus: std::thread::available_parallelism().map_or(1, usize::from),
            extensions: detected_extensions(),
        }
    }

    /// Whether the CPU has an int8 dot-product instruction (AVX-512 VNNI or AVX-VNNI), which
    /// ONNX Runtime's int8 matrix products use instead of AVX2's multiply-add pairs.
    pub fn has_vnni(&self) -> bool {
        self.extensions
            .iter()
            .any(|&extension| extension == "AVX-VNNI" || extension == "AVX-512VNNI")
    }
}

#[cfg(target_arch = "x86_64")]
fn detected_extensions() -> Vec<&'static str> {
    let candidates = [
        ("AVX2", std::arch::is_x86_feature_detected!("avx2")),
        ("FMA", std::arch::is_x86_feature_detected!("fma")),
        ("F16C", std::arch::is_x86_feature_detected!("f16c")),
        ("AVX-VNNI", std::arch::is_x86_feature_detected!("avxvnni")),
        ("AVX-512F", std::arch::is_x86_feature_detected!("avx512f")),
        ("AVX-512BW", std::arch::is_x86_feature_detected!("avx512bw")),
        (
            "AVX-512VNNI",
            std::arch::is_x86_feature_detected!("avx512vnni"),
        ),
    ];
    candidates
        .into_iter()
        .filter_map(|(name, present)| present.then_some(name))
        .collect()
}

#[cfg(not(target_arch = "x86_64"))]
fn detected_extensions() -> Vec<&'static str> {
    Vec::new()
}

impl fmt::Display for CpuFeatures {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let extensions = if self.extensions.is_empty() {
            "none of AVX2/FMA/VNNI/AVX-512".to_owned()
        } else {
            self.extensions.join(" ")
        };
        write!(f, "CPU: {} ({} CPUs; {extensions})", self.model, self.cpus)
    }
}

/// Options of a session.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SessionOptions {
    /// Threads of the intra-op pool (at least 1).
    pub intra_threads: usize,
    /// Whether idle pool threads spin-wait (off by default: it steals the CPU from the control
    /// loop and the other sessions on a small machine).
    pub spinning: bool,
}

impl Default for SessionOptions {
    fn default() -> Self {
        Self {
            intra_threads: 1,
            spinning: false,
        }
    }
}

/// A loaded ONNX Runtime: the library and the process's environment. Cheap to clone.
#[derive(Clone)]
pub struct OnnxRuntime {
    environment: ort::environment::Environment,
    library_path: PathBuf,
}

impl fmt::Debug for OnnxRuntime {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("OnnxRuntime")
            .field("library_path", &self.library_path)
            .finish_non_exhaustive()
    }
}

/// The runtime loaded in this process, if any (ONNX Runtime's library and environment are
/// process-wide, so this is too).
static LOADED: Mutex<Option<OnnxRuntime>> = Mutex::new(None);

impl OnnxRuntime {
    /// Loads the library named by `ORT_DYLIB_PATH`.
    pub fn from_env() -> Result<Self> {
        match std::env::var_os(ORT_DYLIB_ENV) {
            Some(path) if !path.is_empty() => Self::load(Path::new(&path)),
            _ => Err(OnnxError::LibraryPathUnset),
        }
    }

    /// Loads the library at `path` (or returns the runtime already loaded from that file).
    pub fn load(path: &Path) -> Result<Self> {
        if !path.is_file() {
            return Err(OnnxError::LibraryMissing {
                path: path.to_owned(),
            });
        }
        let canonical = path.canonicalize().unwrap_or_else(|_| path.to_owned());
        let mut loaded = LOADED.lock();
        if let Some(runtime) = loaded.as_ref() {
            if runtime.library_path == canonical {
                return Ok(runtime.clone());
            }
            return Err(OnnxError::AlreadyLoaded {
                loaded: runtime.library_path.clone(),
                requested: canonical,
            });
        }
        let builder = ort::init_from(&canonical).map_err(|error| match error {
            ort::LoadDynamicError::BadVersion { version_str, .. } => OnnxError::WrongVersion {
                path: canonical.clone(),
                found: version_str,
            },
            other => OnnxError::NotOnnxRuntime {
                path: canonical.clone(),
                reason: other.to_string(),
            },
        })?;
        let environment = builder
            .with_name("pptac")
            .build()
            .map_err(runtime_error("creating the environment"))?;
        let runtime = Self {
            environment,
            library_path: canonical,
        };
        *loaded = Some(runtime.clone());
        Ok(runtime)
    }

    /// The library file in use.
    pub fn library_path(&self) -> &Path {
        &self.library_path
    }

    /// ONNX Runtime's build description (version, commit, flags).
    pub fn build_info(&self) -> &'static str {
        ort::info()
    }

    /// Loads the model at `model_path` into a session.
    pub fn session(&self, model_path: &Path, options: SessionOptions) -> Result<OnnxSession> {
        if !model_path.is_file() {
            return Err(OnnxError::ModelMissing {
                path: model_path.to_owned(),
            });
        }
        let invalid =
            |error: ort::Error<ort::session::builder::SessionBuilder>| OnnxError::ModelInvalid {
                path: model_path.to_owned(),
                reason: error.to_string(),
            };
        let session = Session::builder(&self.environment)
            .map_err(runtime_error("creating session options"))?
            .with_intra_threads(options.intra_threads.max(1))
            .map_err(invalid)?
            .with_inter_threads(1)
            .map_err(invalid)?
            .with_intra_op_spinning(options.spinning)
            .map_err(invalid)?
            .with_inter_op_spinning(options.spinning)
            .map_err(invalid)?
            .commit_from_file(model_path)
            .map_err(|error| OnnxError::ModelInvalid {
                path: model_path.to_owned(),
                reason: error.to_string(),
            })?;
        let model = model_path.file_name().map_or_else(
            || model_path.display().to_string(),
            |name| name.to_string_lossy().into_owned(),
        );
        Ok(OnnxSession {
            inputs: session
                .inputs()
                .iter()
                .map(|outlet| TensorSpec::from_outlet(outlet.name(), outlet.dtype()))
                .collect(),
            outputs: session
                .outputs()
                .iter()
                .map(|outlet| TensorSpec::from_outlet(outlet.name(), outlet.dtype()))
                .collect(),
            session,
            model,
        })
    }
}

/// An f32 tensor handed to or returned by [`OnnxSession::run_f32`]: row-major data and shape.
#[derive(Debug, Clone, PartialEq)]
pub struct F32Tensor {
    /// Dimensions.
    pub shape: Vec<usize>,
    /// Elements, row-major (`shape`'s product of them).
    pub data: Vec<f32>,
}

/// A model loaded into ONNX Runtime, with its declared inputs and outputs.
pub struct OnnxSession {
    session: Session,
    model: String,
    inputs: Vec<TensorSpec>,
    outputs: Vec<TensorSpec>,
}

impl fmt::Debug for OnnxSession {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("OnnxSession")
            .field("model", &self.model)
            .field("inputs", &self.inputs)
            .field("outputs", &self.outputs)
            .finish_non_exhaustive()
    }
}

impl OnnxSession {
    /// The model's file name (for messages).
    pub fn model(&self) -> &str {
        &self.model
    }

    /// The model's inputs, in graph order.
    pub fn inputs(&self) -> &[TensorSpec] {
        &self.inputs
    }

    /// The model's outputs, in graph order.
    pub fn outputs(&self) -> &[TensorSpec] {
        &self.outputs
    }

    /// Checks that the model has exactly `inputs.len()` inputs and `outputs.len()` outputs,
    /// each an f32 tensor of the given dimensions ([`Dim::Any`] for a dynamic axis, which the
    /// model must also declare dynamic).
    pub fn expect_f32_signature(&self, inputs: &[&[Dim]], outputs: &[&[Dim]]) -> Result<()> {
        self.expect_side("input", &self.inputs, inputs)?;
        self.expect_side("output", &self.outputs, outputs)
    }

    fn expect_side(&self, side: &str, have: &[TensorSpec], want: &[&[Dim]]) -> Result<()> {
        for (index, expected) in want.iter().enumerate() {
            match have.get(index) {
                Some(spec) if spec.matches_f32(expected) => {}
                Some(spec) => {
                    return Err(OnnxError::ShapeMismatch {
                        model: self.model.clone(),
                        tensor: spec.name.clone(),
                        expected: describe_f32(expected),
                        found: spec.to_string(),
                    });
                }
                None => {
                    return Err(OnnxError::ShapeMismatch {
                        model: self.model.clone(),
                        tensor: format!("{side} #{index}"),
                        expected: describe_f32(expected),
                        found: "missing".to_owned(),
                    });
                }
            }
        }
        if let Some(extra) = have.get(want.len()) {
            return Err(OnnxError::ShapeMismatch {
                model: self.model.clone(),
                tensor: extra.name.clone(),
                expected: format!("no {side} #{}", want.len()),
                found: extra.to_string(),
            });
        }
        Ok(())
    }

    /// Runs the model on f32 inputs given as (shape, row-major data), in graph order, and
    /// returns every output as f32. Inputs whose count, rank or fixed dimensions disagree with
    /// the model's declaration are refused with [`OnnxError::ShapeMismatch`] before running.
    pub fn run_f32(&mut self, inputs: &[(&[usize], &[f32])]) -> Result<Vec<F32Tensor>> {
        if inputs.len() != self.inputs.len() {
            return Err(OnnxError::ShapeMismatch {
                model: self.model.clone(),
                tensor: "inputs".to_owned(),
                expected: format!("{} input tensors", self.inputs.len()),
                found: format!("{}", inputs.len()),
            });
        }
        let mut values = Vec::with_capacity(inputs.len());
        for (spec, (shape, data)) in self.inputs.iter().zip(inputs) {
            let given: Vec<Dim> = shape.iter().map(|&size| Dim::Fixed(size)).collect();
            let declared_ok = spec.shape.as_deref().is_some_and(|declared| {
                declared.len() == shape.len()
                    && declared
                        .iter()
                        .zip(shape.iter())
                        .all(|(dim, &size)| matches!(dim, Dim::Any) || *dim == Dim::Fixed(size))
            });
            let count: usize = shape.iter().product();
            if !declared_ok || count != data.len() {
                return Err(OnnxError::ShapeMismatch {
                    model: self.model.clone(),
                    tensor: spec.name.clone(),
                    expected: spec.to_string(),
                    found: format!("{} with {} elements", describe_f32(&given), data.len()),
                });
            }
            let tensor = Tensor::from_array((shape.to_vec(), data.to_vec()))
                .map_err(runtime_error("creating an input tensor"))?;
            values.push(ort::session::SessionInputValue::from(tensor));
        }
        let outputs = self
            .session
            .run(values.as_slice())
            .map_err(runtime_error("running the model"))?;
        let mut results = Vec::with_capacity(outputs.len());
        for (_, value) in outputs.iter() {
            let (shape, data) = value
                .try_extract_tensor::<f32>()
                .map_err(runtime_error("reading an output"))?;
            results.push(F32Tensor {
                shape: shape.iter().map(|&size| size.max(0) as usize).collect(),
                data: data.to_vec(),
            });
        }
        Ok(results)
    }
}
