//! The agent's six discrete actions (paper §3.2) and their network indices: the one place the
//! action count is defined. The simulator moves by them, the network's RL tail has one output per
//! action ([`Action::COUNT`]), the wire checks a transition's action index against it and the
//! replay snapshot records it.

/// The six actions, in the agent's frame (paper §3.2). The discriminant is the network's action
/// index.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u8)]
pub enum Action {
    /// One cell along the viewing direction (+x of the agent).
    Forward = 0,
    /// One cell backwards.
    Backward = 1,
    /// One cell to the agent's left (+y of the agent).
    Left = 2,
    /// One cell to the agent's right.
    Right = 3,
    /// Rotate 90° counter-clockwise (seen from above).
    RotateCcw = 4,
    /// Rotate 90° clockwise.
    RotateCw = 5,
}

impl Action {
    /// Number of actions.
    pub const COUNT: usize = 6;
    /// All actions in index order.
    pub const ALL: [Action; 6] =
        [Action::Forward, Action::Backward, Action::Left, Action::Right, Action::RotateCcw, Action::RotateCw];

    /// The action with network index `i`.
    pub fn from_index(i: usize) -> Option<Action> {
        Action::ALL.get(i).copied()
    }

    /// The network index.
    pub fn index(self) -> usize {
        self as usize
    }

    /// For moves, the direction in quarter turns relative to the agent's yaw.
    pub fn move_offset(self) -> Option<u8> {
        match self {
            Action::Forward => Some(0),
            Action::Left => Some(1),
            Action::Backward => Some(2),
            Action::Right => Some(3),
            _ => None,
        }
    }
}

impl std::fmt::Display for Action {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Action::Forward => "forward",
            Action::Backward => "backward",
            Action::Left => "left",
            Action::Right => "right",
            Action::RotateCcw => "rotate-ccw",
            Action::RotateCw => "rotate-cw",
        })
    }
}
