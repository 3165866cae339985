//! Robot presets: which client keys fill which model camera slot, how the state vector is
//! assembled, and how many action dims the robot takes. Facts from openpi's
//! `policies/droid_policy.py` (`DroidInputs` / `DroidOutputs`) and `libero_policy.py`.
//!
//! For pi0 / pi0.5 both fill `base_0_rgb` with the third-person view and `left_wrist_0_rgb` with
//! the wrist view; `right_wrist_0_rgb` gets `zeros_like(base image)` with mask False, i.e. the
//! model sees an absent camera. Slots a preset does not list are therefore absent.

use super::error::PreprocessError;

/// The model's camera slots, in prefix order.
pub const MODEL_SLOTS: [&str; 3] = ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"];

/// How one kind of robot's observations map onto the model's inputs and its actions back.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RobotPreset {
    /// "droid", "libero", "generic" or "point2d".
    pub name: String,
    /// `(client key, model slot)`, in slot order.
    pub cameras: Vec<(String, String)>,
    /// `(client key, length)`: the state is these arrays concatenated in this order.
    pub state_keys: Vec<(String, usize)>,
    /// Action dims returned to the robot (the model's chunk is trimmed to these). 0: not trimmed.
    pub action_dim: usize,
    /// Key of the task text in openpi observations.
    pub prompt_key: String,
}

impl RobotPreset {
    /// DROID: exterior view -> base, left wrist -> left wrist, 7 joint positions + 1 gripper
    /// position in, 8 actions out (7 joint velocities + gripper position).
    pub fn droid() -> Self {
        Self {
            name: "droid".into(),
            cameras: vec![
                (
                    "observation/exterior_image_1_left".into(),
                    "base_0_rgb".into(),
                ),
                (
                    "observation/wrist_image_left".into(),
                    "left_wrist_0_rgb".into(),
                ),
            ],
            state_keys: vec![
                ("observation/joint_position".into(), 7),
                ("observation/gripper_position".into(), 1),
            ],
            action_dim: 8,
            prompt_key: "prompt".into(),
        }
    }

    /// LIBERO: agent view -> base, wrist -> left wrist, 8-dim state, 7 actions.
    pub fn libero() -> Self {
        Self {
            name: "libero".into(),
            cameras: vec![
                ("observation/image".into(), "base_0_rgb".into()),
                ("observation/wrist_image".into(), "left_wrist_0_rgb".into()),
            ],
            state_keys: vec![("observation/state".into(), 8)],
            action_dim: 7,
            prompt_key: "prompt".into(),
        }
    }

    /// Clients that already speak the model's slot names: each slot's key is the slot name, the
    /// state is one `state` array of `state_dim` values (none if 0).
    pub fn generic(slots: &[&str], state_dim: usize, action_dim: usize) -> Self {
        Self {
            name: "generic".into(),
            cameras: slots
                .iter()
                .map(|s| (s.to_string(), s.to_string()))
                .collect(),
            state_keys: if state_dim == 0 {
                vec![]
            } else {
                vec![("state".into(), state_dim)]
            },
            action_dim,
            prompt_key: "prompt".into(),
        }
    }

    /// `droid`, `libero`, or `generic` (all three slots, no state keys, actions untrimmed: the
    /// caller fills in the checkpoint's sizes).
    pub fn by_name(name: &str) -> Result<Self, PreprocessError> {
        match name {
            "droid" => Ok(Self::droid()),
            "libero" => Ok(Self::libero()),
            "generic" => Ok(Self::generic(&MODEL_SLOTS, 0, 0)),
            // The miniature task's point robot (`imle-vla mini-task`): one camera, (x, y) in,
            // target (x, y) out.
            "point2d" => Ok(Self {
                name: "point2d".into(),
                ..Self::generic(&["base_0_rgb"], 2, 2)
            }),
            other => Err(PreprocessError::new(format!(
                "unknown robot preset `{other}`; expected one of: droid, libero, generic, point2d"
            ))),
        }
    }

    /// The robot a LeRobot config's features describe: `cameras` (feature keys, in the order
    /// LeRobot feeds them to the model, i.e. model slots 0, 1, 2), the state length and the action
    /// width. DROID-shaped (8 state, 8 actions) and LIBERO-shaped (8 state, 7 actions) features
    /// with an exterior view first get those presets, so openpi's clients work as they are; any
    /// other robot gets a preset whose keys are the feature names. Returns the preset and why.
    pub fn from_features(
        cameras: &[String],
        state_key: &str,
        state_dim: usize,
        action_dim: usize,
    ) -> Result<(Self, String), PreprocessError> {
        if cameras.is_empty() || cameras.len() > MODEL_SLOTS.len() {
            return Err(PreprocessError::new(format!(
                "the checkpoint's features list {} cameras; pi0.5 has {} camera slots",
                cameras.len(),
                MODEL_SLOTS.len()
            )));
        }
        let wrist_first = cameras[0].contains("wrist");
        let two_views = cameras.len() >= 2;
        let named = |p: Self, why: &str| {
            let order: Vec<String> = p
                .cameras
                .iter()
                .zip(cameras)
                .map(|((key, slot), feat)| format!("{feat} -> {slot} (client key {key})"))
                .collect();
            (p, format!("{why}; cameras {}", order.join(", ")))
        };
        if two_views && !wrist_first && state_dim == 8 && action_dim == 8 {
            return Ok(named(
                Self::droid(),
                "preset `droid` from the features (8-dim state, 8 actions)",
            ));
        }
        if two_views && !wrist_first && state_dim == 8 && action_dim == 7 {
            return Ok(named(
                Self::libero(),
                "preset `libero` from the features (8-dim state, 7 actions)",
            ));
        }
        let p = Self {
            name: "lerobot".into(),
            cameras: cameras
                .iter()
                .zip(MODEL_SLOTS)
                .map(|(k, slot)| (k.clone(), slot.to_string()))
                .collect(),
            state_keys: if state_dim == 0 {
                vec![]
            } else {
                vec![(state_key.to_string(), state_dim)]
            },
            action_dim,
            prompt_key: "prompt".into(),
        };
        let why = format!(
            "preset `lerobot` from the features ({state_dim}-dim state, {action_dim} actions): the              feature names are the observation keys"
        );
        Ok(named(p, &why))
    }

    /// Total state length (0 when the preset takes no state).
    pub fn state_dim(&self) -> usize {
        self.state_keys.iter().map(|(_, n)| n).sum()
    }

    /// The model slot a client key fills.
    pub fn slot_for_key(&self, key: &str) -> Option<&str> {
        self.cameras
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, s)| s.as_str())
    }

    /// The client key that fills a model slot.
    pub fn key_for_slot(&self, slot: &str) -> Option<&str> {
        self.cameras
            .iter()
            .find(|(_, s)| s == slot)
            .map(|(k, _)| k.as_str())
    }

    /// Model slots this robot never fills (sent to the model as absent cameras).
    pub fn absent_slots(&self) -> Vec<&'static str> {
        MODEL_SLOTS
            .iter()
            .copied()
            .filter(|s| self.key_for_slot(s).is_none())
            .collect()
    }

    /// Concatenate the state arrays in preset order, checking each one's length. `get` looks a
    /// key up in the client's observation (a scalar gripper position is a 1-element slice).
    pub fn gather_state<'a, F>(&self, mut get: F) -> Result<Vec<f32>, PreprocessError>
    where
        F: FnMut(&str) -> Option<&'a [f32]>,
    {
        let mut state = Vec::with_capacity(self.state_dim());
        for (key, len) in &self.state_keys {
            let values = get(key).ok_or_else(|| {
                PreprocessError::new(format!(
                    "{} observation is missing `{key}` ({len} values)",
                    self.name
                ))
            })?;
            if values.len() != *len {
                return Err(PreprocessError::new(format!(
                    "{} observation `{key}` has {} values, expected {len}",
                    self.name,
                    values.len()
                )));
            }
            state.extend_from_slice(values);
        }
        Ok(state)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    #[test]
    fn droid_layout() {
        let d = RobotPreset::droid();
        assert_eq!(
            d.slot_for_key("observation/exterior_image_1_left"),
            Some("base_0_rgb")
        );
        assert_eq!(
            d.slot_for_key("observation/wrist_image_left"),
            Some("left_wrist_0_rgb")
        );
        assert_eq!(d.absent_slots(), vec!["right_wrist_0_rgb"]);
        assert_eq!(d.state_dim(), 8);
        assert_eq!(d.action_dim, 8);
    }

    #[test]
    fn libero_layout() {
        let l = RobotPreset::libero();
        assert_eq!(l.key_for_slot("base_0_rgb"), Some("observation/image"));
        assert_eq!(
            l.key_for_slot("left_wrist_0_rgb"),
            Some("observation/wrist_image")
        );
        assert_eq!(l.key_for_slot("right_wrist_0_rgb"), None);
        assert_eq!(l.state_dim(), 8);
        assert_eq!(l.action_dim, 7);
    }

    #[test]
    fn by_name_and_generic() {
        assert_eq!(RobotPreset::by_name("droid").unwrap(), RobotPreset::droid());
        assert_eq!(
            RobotPreset::by_name("libero").unwrap(),
            RobotPreset::libero()
        );
        let g = RobotPreset::by_name("generic").unwrap();
        assert!(g.absent_slots().is_empty());
        assert_eq!(
            g.slot_for_key("right_wrist_0_rgb"),
            Some("right_wrist_0_rgb")
        );
        let e = RobotPreset::by_name("aloha").unwrap_err().to_string();
        assert!(e.contains("aloha") && e.contains("droid"), "{e}");
        let g = RobotPreset::generic(&["base_0_rgb"], 14, 14);
        assert_eq!(
            g.absent_slots(),
            vec!["left_wrist_0_rgb", "right_wrist_0_rgb"]
        );
        assert_eq!(g.state_keys, vec![("state".to_string(), 14)]);
    }

    #[test]
    fn gather_state_concatenates_in_order_and_checks_lengths() {
        let d = RobotPreset::droid();
        let joints: Vec<f32> = (0..7).map(|i| i as f32).collect();
        let grip = vec![0.5f32];
        let mut obs: HashMap<&str, &[f32]> = HashMap::new();
        obs.insert("observation/gripper_position", &grip);
        obs.insert("observation/joint_position", &joints);
        let s = d.gather_state(|k| obs.get(k).copied()).unwrap();
        assert_eq!(s, vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 0.5]);

        obs.insert("observation/joint_position", &joints[..6]);
        let e = d
            .gather_state(|k| obs.get(k).copied())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("joint_position") && e.contains("6 values") && e.contains('7'),
            "{e}"
        );
        obs.remove("observation/gripper_position");
        obs.insert("observation/joint_position", &joints);
        let e = d
            .gather_state(|k| obs.get(k).copied())
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing `observation/gripper_position`"), "{e}");
    }
}
