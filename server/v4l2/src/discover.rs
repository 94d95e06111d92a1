//! Finding a camera by its name or USB serial number in sysfs.
//!
//! Four identical OV9281 boards have the same name, and `/dev/videoN` numbers change with the
//! plug order, so the lab file names each sensor's camera by its USB serial number
//! (`/sys/class/video4linux/videoN/device/../serial`). A path (`/dev/video2`, or a stable
//! `/dev/v4l/by-id/...` link) is taken as is.

use std::path::{Path, PathBuf};

/// The sysfs folder listing video devices.
pub const SYSFS_VIDEO4LINUX: &str = "/sys/class/video4linux";

/// One video device node as seen in sysfs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct VideoNode {
    /// Device file, e.g. `/dev/video2`.
    pub path: PathBuf,
    /// The driver's name of the device (`name` in sysfs), e.g. `Arducam OV9281 USB Camera`.
    pub name: String,
    /// USB serial number of the camera, when it is a USB device that has one.
    pub serial: Option<String>,
    /// Node index within the device (`index` in sysfs): UVC cameras create node 0 for the
    /// frames and node 1 for metadata; only node 0 captures.
    pub index: u32,
}

impl VideoNode {
    fn describe(&self) -> String {
        format!(
            "{} (name \"{}\", serial {})",
            self.path.display(),
            self.name,
            self.serial.as_deref().unwrap_or("none")
        )
    }
}

/// Why a device specification did not name exactly one camera.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DiscoverError {
    /// No capture node matches.
    #[error("no video capture device with serial or name \"{spec}\"; present: {present}")]
    NotFound {
        /// The specification from the config.
        spec: String,
        /// The capture nodes present, for the message.
        present: String,
    },
    /// Several capture nodes match (the same name on several cameras).
    #[error("\"{spec}\" matches several cameras: {matches}; name the camera by its serial")]
    Ambiguous {
        /// The specification from the config.
        spec: String,
        /// The matching nodes.
        matches: String,
    },
}

/// Reads the video nodes below `class_dir` (normally [`SYSFS_VIDEO4LINUX`]); device files are
/// taken to be `dev_dir/<node name>` (normally `/dev`). A missing `class_dir` gives an empty
/// list (a machine without any camera).
pub fn scan_video_nodes(class_dir: &Path, dev_dir: &Path) -> std::io::Result<Vec<VideoNode>> {
    let entries = match std::fs::read_dir(class_dir) {
        Ok(entries) => entries,
        Err(error) if error.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(error) => return Err(error),
    };
    let read_trimmed = |path: PathBuf| {
        std::fs::read_to_string(path)
            .ok()
            .map(|text| text.trim().to_string())
    };
    let mut nodes = Vec::new();
    for entry in entries {
        let entry = entry?;
        let node_name = entry.file_name().to_string_lossy().into_owned();
        if !node_name.starts_with("video") {
            continue;
        }
        let sys_dir = entry.path();
        let name = read_trimmed(sys_dir.join("name")).unwrap_or_default();
        let index = read_trimmed(sys_dir.join("index"))
            .and_then(|text| text.parse().ok())
            .unwrap_or(0);
        // `device` links to the USB interface; the USB device, which carries the serial, is
        // its parent.
        let serial = std::fs::canonicalize(sys_dir.join("device"))
            .ok()
            .and_then(|interface| interface.parent().map(|usb| usb.join("serial")))
            .and_then(read_trimmed)
            .filter(|serial| !serial.is_empty());
        nodes.push(VideoNode {
            path: dev_dir.join(&node_name),
            name,
            serial,
            index,
        });
    }
    nodes.sort_by(|a, b| a.path.cmp(&b.path));
    Ok(nodes)
}

/// The device file a config's `device` names: a path (starting with `/`) as is; otherwise the
/// capture node whose USB serial equals `spec`, or failing that the one whose name equals it.
pub fn resolve_device(spec: &str, nodes: &[VideoNode]) -> Result<PathBuf, DiscoverError> {
    if spec.starts_with('/') {
        return Ok(PathBuf::from(spec));
    }
    let capture: Vec<&VideoNode> = nodes.iter().filter(|node| node.index == 0).collect();
    let by_serial: Vec<&VideoNode> = capture
        .iter()
        .copied()
        .filter(|node| node.serial.as_deref() == Some(spec))
        .collect();
    let matches = if by_serial.is_empty() {
        capture
            .iter()
            .copied()
            .filter(|node| node.name == spec)
            .collect()
    } else {
        by_serial
    };
    let list = |nodes: &[&VideoNode]| {
        if nodes.is_empty() {
            "none".to_string()
        } else {
            nodes
                .iter()
                .map(|node| node.describe())
                .collect::<Vec<_>>()
                .join(", ")
        }
    };
    match matches.as_slice() {
        [one] => Ok(one.path.clone()),
        [] => Err(DiscoverError::NotFound {
            spec: spec.into(),
            present: list(&capture),
        }),
        several => Err(DiscoverError::Ambiguous {
            spec: spec.into(),
            matches: list(several),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A sysfs-like tree: two OV9281 boards (each with a capture and a metadata node) and a
    /// built-in webcam without a serial.
    fn fake_sysfs(root: &Path) -> PathBuf {
        let class = root.join("class");
        let add = |node: &str, name: &str, index: u32, usb: &str, serial: Option<&str>| {
            let interface = root.join("devices").join(usb).join(format!("{usb}:1.0"));
            std::fs::create_dir_all(&interface).unwrap();
            if let Some(serial) = serial {
                std::fs::write(root.join("devices").join(usb).join("serial"), serial).unwrap();
            }
            let dir = class.join(node);
            std::fs::create_dir_all(&dir).unwrap();
            std::fs::write(dir.join("name"), format!("{name}\n")).unwrap();
            std::fs::write(dir.join("index"), format!("{index}\n")).unwrap();
            std::os::unix::fs::symlink(&interface, dir.join("device")).unwrap();
        };
        add("video0", "Integrated Webcam", 0, "1-5", None);
        add("video1", "Integrated Webcam", 1, "1-5", None);
        add(
            "video2",
            "Arducam OV9281 USB Camera",
            0,
            "1-1.1",
            Some("UC621A"),
        );
        add(
            "video3",
            "Arducam OV9281 USB Camera",
            1,
            "1-1.1",
            Some("UC621A"),
        );
        add(
            "video4",
            "Arducam OV9281 USB Camera",
            0,
            "1-1.2",
            Some("UC621B"),
        );
        add(
            "video5",
            "Arducam OV9281 USB Camera",
            1,
            "1-1.2",
            Some("UC621B"),
        );
        class
    }

    fn temp_root(test: &str) -> PathBuf {
        let root = std::env::temp_dir().join(format!("pptac-v4l2-{test}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).unwrap();
        root
    }

    #[test]
    fn nodes_are_read_with_names_indices_and_serials() {
        let root = temp_root("scan");
        let nodes = scan_video_nodes(&fake_sysfs(&root), Path::new("/dev")).unwrap();
        assert_eq!(nodes.len(), 6);
        assert_eq!(
            nodes[2],
            VideoNode {
                path: "/dev/video2".into(),
                name: "Arducam OV9281 USB Camera".into(),
                serial: Some("UC621A".into()),
                index: 0
            }
        );
        assert_eq!(nodes[0].serial, None);
        assert_eq!(nodes[5].index, 1);
        std::fs::remove_dir_all(root).unwrap();
    }

    #[test]
    fn serials_and_unique_names_resolve_to_the_capture_node() {
        let root = temp_root("resolve");
        let nodes = scan_video_nodes(&fake_sysfs(&root), Path::new("/dev")).unwrap();
        assert_eq!(
            resolve_device("UC621B", &nodes).unwrap(),
            PathBuf::from("/dev/video4")
        );
        assert_eq!(
            resolve_device("Integrated Webcam", &nodes).unwrap(),
            PathBuf::from("/dev/video0")
        );
        assert_eq!(
            resolve_device("/dev/v4l/by-id/usb-x-video-index0", &nodes).unwrap(),
            PathBuf::from("/dev/v4l/by-id/usb-x-video-index0")
        );
        std::fs::remove_dir_all(root).unwrap();
    }

    #[test]
    fn ambiguous_and_missing_cameras_are_explained() {
        let root = temp_root("ambiguous");
        let nodes = scan_video_nodes(&fake_sysfs(&root), Path::new("/dev")).unwrap();
        let error = resolve_device("Arducam OV9281 USB Camera", &nodes).unwrap_err();
        let text = error.to_string();
        assert!(matches!(error, DiscoverError::Ambiguous { .. }));
        assert!(
            text.contains("/dev/video2") && text.contains("/dev/video4"),
            "{text}"
        );
        assert!(
            !text.contains("/dev/video3"),
            "metadata nodes are no candidates: {text}"
        );
        let error = resolve_device("UC999", &nodes).unwrap_err();
        assert!(error.to_string().contains("serial UC621A"), "{error}");
        assert_eq!(
            scan_video_nodes(&root.join("absent"), Path::new("/dev")).unwrap(),
            []
        );
        std::fs::remove_dir_all(root).unwrap();
    }
}
