//! The two cameras of the rig.

/// One camera of the dual-camera rig. The code is also the camera's index in
/// [`FramePairHeader::cameras`](crate::FramePairHeader::cameras).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u32)]
pub enum CameraId {
    /// CAM-120: the wide camera (120° horizontal field of view); runs the full segmentation network.
    Cam120 = 0,
    /// CAM-60: the narrow camera (60° horizontal field of view), almost entirely inside CAM-120's view.
    Cam60 = 1,
}

impl CameraId {
    /// Both cameras, in wire order.
    pub const ALL: [CameraId; 2] = [CameraId::Cam120, CameraId::Cam60];

    /// The stable wire code (`0` for CAM-120, `1` for CAM-60).
    pub const fn code(self) -> u32 {
        self as u32
    }

    /// The index into per-camera arrays (equal to the code).
    pub const fn index(self) -> usize {
        self as usize
    }

    /// The camera with wire code `code`, if any.
    pub const fn from_code(code: u32) -> Option<CameraId> {
        match code {
            0 => Some(CameraId::Cam120),
            1 => Some(CameraId::Cam60),
            _ => None,
        }
    }

    /// The lower-case name used in service names and logs (`cam120`, `cam60`).
    pub const fn name(self) -> &'static str {
        match self {
            CameraId::Cam120 => "cam120",
            CameraId::Cam60 => "cam60",
        }
    }
}

impl core::fmt::Display for CameraId {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_round_trip_and_index_the_wire_arrays() {
        for (index, camera) in CameraId::ALL.into_iter().enumerate() {
            assert_eq!(camera.index(), index);
            assert_eq!(CameraId::from_code(camera.code()), Some(camera));
        }
        assert_eq!(CameraId::from_code(2), None);
        assert_eq!(CameraId::Cam120.to_string(), "cam120");
    }
}
