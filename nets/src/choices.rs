//! The discrete choices of a computation, recorded from one run of it and replayed in another
//! (issue 44's instrument: an f32 update checked against its f64 reference with the f64 run's
//! choices, so that the two differ by rounding only and never by a flipped choice).
//!
//! A choice is an index tensor a computation derives from values and then follows without a
//! gradient: the CSS and FPS selections and the K-NN neighbours ([`crate::ops`]), the argmax of
//! every max-pool ([`max_dim`]: over a point's neighbours, over a decoder's blocks, over a cloud's
//! points in the RL tail), which entries of each training-mode ReLU pass ([`relu`]) and the
//! double-Q argmax of the learner. Near a tie, f32 and f64 can pick
//! differently, and one different pick changes everything downstream by far more than rounding.
//!
//! Off (the default, on every thread) each choice is the one computed and nothing is kept: the
//! maths is bitwise what it would be without this module; a thread-local read is the only cost.
//! Inside [`record`] every choice is also copied onto a [`Tape`]; inside [`replay`] every choice is
//! still computed (and counted where it differs from the tape), but the tape's is used. The
//! computation must make its choices in the same order both times: the learner's sequential update
//! does (`learner.overlap_next = false`; the overlapped one runs forwards on another thread, which
//! this thread's tape does not see). A random choice that is not an index (dropout's masks) is not
//! taped: the instrument runs networks without dropout.
//!
//! [`observe`] puts named intermediate values (log-probabilities, Q-values, the target
//! distribution) beside the choices, so the two runs can be compared inside, not only at the loss.

use std::cell::RefCell;
use std::collections::BTreeMap;

use tch::Tensor;

/// The choices of one computation in the order it made them, with what it showed ([`observe`]).
#[derive(Debug, Default)]
pub struct Tape {
    /// `(kind of choice, indices)`, in order.
    choices: Vec<(&'static str, Tensor)>,
    /// The values shown with [`observe`], in order.
    observed: Vec<(String, Tensor)>,
    /// In a replay: per kind of choice, how many were made and how many index entries differed
    /// from the tape's.
    differed: BTreeMap<&'static str, Differed>,
}

/// How a replay's own choices of one kind compared with the tape's.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Differed {
    /// Choices of this kind made.
    pub choices: usize,
    /// Index entries of this kind.
    pub entries: i64,
    /// Index entries whose own value differed from the tape's.
    pub differing: i64,
}

impl Clone for Tape {
    /// The same choices and values (the tensors shared: nothing writes to them).
    fn clone(&self) -> Tape {
        Tape {
            choices: self.choices.iter().map(|(k, t)| (*k, t.shallow_clone())).collect(),
            observed: self.observed.iter().map(|(n, t)| (n.clone(), t.shallow_clone())).collect(),
            differed: self.differed.clone(),
        }
    }
}

impl Tape {
    /// How many choices the tape holds.
    pub fn len(&self) -> usize {
        self.choices.len()
    }

    /// Whether the tape holds no choice.
    pub fn is_empty(&self) -> bool {
        self.choices.is_empty()
    }

    /// The kinds of choice on the tape, with how many of each.
    pub fn kinds(&self) -> BTreeMap<&'static str, usize> {
        let mut m = BTreeMap::new();
        for (k, _) in &self.choices {
            *m.entry(*k).or_insert(0) += 1;
        }
        m
    }

    /// The values shown with [`observe`], in order.
    pub fn observed(&self) -> &[(String, Tensor)] {
        &self.observed
    }

    /// The value shown under `name` (the first, if shown more than once).
    pub fn value(&self, name: &str) -> Option<&Tensor> {
        self.observed.iter().find(|(n, _)| n == name).map(|(_, t)| t)
    }

    /// After a [`replay`]: per kind of choice, how the run's own choices compared with the tape's.
    pub fn differed(&self) -> &BTreeMap<&'static str, Differed> {
        &self.differed
    }
}

enum Mode {
    Record(Tape),
    Replay { tape: Tape, next: usize, own: Tape },
}

thread_local! {
    static ACTIVE: RefCell<Option<Mode>> = const { RefCell::new(None) };
}

/// Runs `f` on this thread with every choice recorded: `f`'s result and the tape.
///
/// # Panics
/// If a recording or a replay is already active on this thread.
pub fn record<R>(f: impl FnOnce() -> R) -> (R, Tape) {
    start(Mode::Record(Tape::default()));
    let r = f();
    match finish() {
        Mode::Record(tape) => (r, tape),
        Mode::Replay { .. } => unreachable!("a recording ends as a recording"),
    }
}

/// Runs `f` on this thread with every choice taken from `tape` (recorded by [`record`] from the same
/// computation): `f`'s result and a tape of what this run showed ([`Tape::observed`]) and how its own
/// choices compared ([`Tape::differed`]).
///
/// # Panics
/// If a recording or a replay is already active on this thread; if `f` makes a choice the tape
/// does not hold at that place (another kind, another shape, or past its end); if `f` makes fewer
/// choices than the tape holds.
pub fn replay<R>(tape: Tape, f: impl FnOnce() -> R) -> (R, Tape) {
    start(Mode::Replay { tape, next: 0, own: Tape::default() });
    let r = f();
    match finish() {
        Mode::Replay { tape, next, own } => {
            assert_eq!(next, tape.choices.len(), "the replay made {next} of the tape's {} choices", tape.choices.len());
            (r, own)
        }
        Mode::Record(_) => unreachable!("a replay ends as a replay"),
    }
}

fn start(mode: Mode) {
    ACTIVE.with(|a| {
        let mut a = a.borrow_mut();
        assert!(a.is_none(), "choices: a recording or replay is already active on this thread");
        *a = Some(mode);
    });
}

fn finish() -> Mode {
    ACTIVE.with(|a| a.borrow_mut().take()).expect("choices: started on this thread")
}

/// A choice of kind `what` whose own value is `own` (an index tensor): `own` itself, unless a
/// replay is active, which returns the tape's choice at this place (on `own`'s device).
pub fn choose(what: &'static str, own: Tensor) -> Tensor {
    ACTIVE.with(|a| match &mut *a.borrow_mut() {
        None => own,
        Some(Mode::Record(tape)) => {
            tape.choices.push((what, own.detach().copy()));
            own
        }
        Some(Mode::Replay { tape, next, own: mine }) => {
            let Some((kind, taped)) = tape.choices.get(*next) else {
                panic!("choices: a {what} choice past the tape's end ({} choices)", tape.choices.len());
            };
            assert!(
                *kind == what && taped.size() == own.size(),
                "choices: choice {next} is a {what} of shape {:?}, the tape holds a {kind} of shape {:?}",
                own.size(),
                taped.size()
            );
            *next += 1;
            let taped = taped.to_device(own.device());
            let d = mine.differed.entry(what).or_default();
            d.choices += 1;
            d.entries += own.numel() as i64;
            d.differing += own.ne_tensor(&taped).sum(tch::Kind::Int64).int64_value(&[]);
            taped
        }
    })
}

/// `x.amax(dim)` with its argmax a choice: off and while recording, `amax` itself (its gradient
/// split among exact ties); in a replay, the entries at the tape's argmax (the whole gradient to
/// the one picked; equal up to rounding wherever the tied entries are the same function of the
/// inputs, as the repeated filler neighbours of a short cloud are).
pub fn max_dim(x: &Tensor, dim: i64) -> Tensor {
    let replaying = match ACTIVE.with(|a| a.borrow().as_ref().map(|m| matches!(m, Mode::Replay { .. }))) {
        None => return x.amax(dim, false),
        Some(r) => r,
    };
    let idx = choose("max", tch::no_grad(|| x.argmax(dim, true)));
    if replaying { x.gather(dim, &idx, false).squeeze_dim(dim) } else { x.amax(dim, false) }
}

/// `x.relu()` with which entries pass a choice (a ReLU is a max with 0: near 0, f32 and f64 can
/// open it differently, and a flipped entry sends or stops a whole gradient): off and while
/// recording, `relu` itself; in a replay, `x` times the tape's mask of open entries.
pub fn relu(x: &Tensor) -> Tensor {
    let replaying = match ACTIVE.with(|a| a.borrow().as_ref().map(|m| matches!(m, Mode::Replay { .. }))) {
        None => return x.relu(),
        Some(r) => r,
    };
    let open = choose("relu", tch::no_grad(|| x.gt(0.0)));
    if replaying { x * open.to_kind(x.kind()) } else { x.relu() }
}

/// Shows `value` under `name` to an active recording or replay (a detached copy); nothing otherwise.
pub fn observe(name: &str, value: &Tensor) {
    ACTIVE.with(|a| {
        let mut a = a.borrow_mut();
        let tape = match &mut *a {
            None => return,
            Some(Mode::Record(tape)) => tape,
            Some(Mode::Replay { own, .. }) => own,
        };
        tape.observed.push((name.to_string(), value.detach().copy()));
    })
}

/// Whether a recording or replay is active on this thread.
pub fn active() -> bool {
    ACTIVE.with(|a| a.borrow().is_some())
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Kind;

    #[test]
    fn a_replay_takes_the_taped_choices_and_counts_its_own_that_differ() {
        let x = Tensor::from_slice(&[1.0f32, 3.0, 2.0, 5.0, 4.0, 0.0]).reshape([2, 3]);
        let ((), tape) = record(|| {
            let _ = choose("pick", x.argmax(1, false));
            observe("x", &x);
        });
        assert_eq!(tape.len(), 1);
        assert_eq!(tape.kinds()[&"pick"], 1);
        let y = Tensor::from_slice(&[1.0f32, 0.0, 2.0, 5.0, 4.0, 0.0]).reshape([2, 3]);
        let (got, own) = replay(tape, || choose("pick", y.argmax(1, false)));
        assert_eq!(Vec::<i64>::try_from(got).unwrap(), vec![1, 0]);
        assert_eq!(own.differed()[&"pick"], Differed { choices: 1, entries: 2, differing: 1 });
        assert!(own.observed().is_empty());
    }

    #[test]
    fn max_dim_is_amax_off_and_recording_and_the_taped_entries_in_a_replay() {
        let x = Tensor::from_slice(&[1.0f64, 3.0, 2.0, 5.0, 4.0, 0.0]).reshape([2, 3]).set_requires_grad(true);
        let off = max_dim(&x, 1);
        assert_eq!(Vec::<f64>::try_from(&off).unwrap(), vec![3.0, 5.0]);
        let (rec, tape) = record(|| max_dim(&x, 1));
        assert_eq!(Vec::<f64>::try_from(&rec).unwrap(), vec![3.0, 5.0]);
        let y = Tensor::from_slice(&[1.0f64, 3.0, 4.0, 5.0, 4.0, 0.0]).reshape([2, 3]).set_requires_grad(true);
        let (got, own) = replay(tape, || max_dim(&y, 1));
        assert_eq!(Vec::<f64>::try_from(&got).unwrap(), vec![3.0, 5.0], "the taped argmax, not the own 4.0");
        assert_eq!(own.differed()[&"max"].differing, 1);
        got.sum(Kind::Double).backward();
        let g = Vec::<f64>::try_from(y.grad().reshape([-1])).unwrap();
        assert_eq!(g, vec![0.0, 1.0, 0.0, 1.0, 0.0, 0.0]);
    }

    #[test]
    #[should_panic(expected = "the tape holds a pick")]
    fn a_replay_of_another_computation_fails_at_the_first_choice_that_does_not_fit() {
        let ((), tape) = record(|| {
            let _ = choose("pick", Tensor::from_slice(&[0i64]));
        });
        let _ = replay(tape, || choose("other", Tensor::from_slice(&[0i64])));
    }
}
