//! Outcomes from the operator at the terminal: an episode that a robot ended without a verdict
//! (no success detector, the horizon reached: `unknown`, labelled by nobody) is put to the person
//! running `pacl`, who answers success, failure or unknown (docs/robot.md, "Outcomes").
//!
//! Asked only when both stdin and stderr are terminals; a run with its input redirected
//! (`< /dev/null`, CI, Slurm) keeps such episodes `unknown`, for `pacl label` later. Never asked:
//! episodes with a verdict (the robot's detector, the operator's label key on the bridge) and
//! episodes an operator stopped (`stopped: ...`), which stay `unknown` on purpose.

use std::io::{BufRead, IsTerminal, Write};
use std::sync::{Arc, Mutex};

use crate::episode::Outcome;

/// Asks someone for the outcome of an episode the robot could not label; `None` keeps it
/// `unknown`.
pub trait OutcomeAsker: Send + Sync + std::fmt::Debug {
    fn ask(&self, episode: &Unlabelled<'_>) -> Option<Outcome>;
}

/// What the operator is told of the episode in question.
#[derive(Debug, Clone, Copy)]
pub struct Unlabelled<'a> {
    /// The robot's identity.
    pub robot: &'a str,
    /// The episode's seed (what its reset carried).
    pub seed: u64,
    /// Control steps executed.
    pub steps: u64,
    /// Why the robot ended it.
    pub reason: &'a str,
}

/// Whether the client asks about an episode the robot ended with `outcome`, labelled by
/// nobody (`labelled_by_nobody`), for `reason`.
pub fn wants_an_answer(outcome: Outcome, labelled_by_nobody: bool, reason: &str) -> bool {
    outcome == Outcome::Unknown && labelled_by_nobody && !reason.starts_with("stopped")
}

/// The asker at this process's terminal, when stdin and stderr are both terminals.
pub fn terminal() -> Option<Arc<dyn OutcomeAsker>> {
    (std::io::stdin().is_terminal() && std::io::stderr().is_terminal()).then(|| Arc::new(Terminal) as Arc<_>)
}

/// The terminal: one question at a time (sessions run in parallel), on stderr, the answer a
/// line of stdin.
#[derive(Debug)]
struct Terminal;

/// One question at a time for the whole process.
static TERMINAL: Mutex<()> = Mutex::new(());

impl OutcomeAsker for Terminal {
    fn ask(&self, episode: &Unlabelled<'_>) -> Option<Outcome> {
        let _turn = TERMINAL.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        let (stdin, mut stderr) = (std::io::stdin(), std::io::stderr());
        ask_outcome(&mut stdin.lock(), &mut stderr, episode).unwrap_or(None)
    }
}

/// How often a reply that is not an answer is asked again before the episode stays unknown.
const ATTEMPTS: usize = 3;

/// Puts the question about `episode` to `output` and reads the answer from `input`: `s` or
/// `success`, `f` or `failure`, `u`, `unknown` or an empty line (unknown); anything else is asked
/// again, at most [`ATTEMPTS`] times; the end of the input keeps it unknown.
pub fn ask_outcome(
    input: &mut impl BufRead,
    output: &mut impl Write,
    episode: &Unlabelled<'_>,
) -> std::io::Result<Option<Outcome>> {
    writeln!(
        output,
        "\n{}: the episode of seed {} ended after {} steps ({}) without a verdict.",
        episode.robot, episode.seed, episode.steps, episode.reason
    )?;
    for _ in 0..ATTEMPTS {
        write!(output, "outcome? [s]uccess, [f]ailure, [u]nknown (Enter: unknown): ")?;
        output.flush()?;
        let mut line = String::new();
        if input.read_line(&mut line)? == 0 {
            writeln!(output)?;
            return Ok(None);
        }
        match line.trim().to_ascii_lowercase().as_str() {
            "s" | "success" => return Ok(Some(Outcome::Success)),
            "f" | "failure" => return Ok(Some(Outcome::Failure)),
            "" | "u" | "unknown" => return Ok(None),
            other => writeln!(output, "`{other}` is not an outcome")?,
        }
    }
    writeln!(output, "kept as unknown (`pacl label DIR --episode ID --outcome ...` labels it later)")?;
    Ok(None)
}

#[cfg(test)]
mod tests {
    use super::*;

    const EPISODE: Unlabelled<'static> = Unlabelled { robot: "fr3-1", seed: 7, steps: 400, reason: "horizon" };

    fn answer(typed: &str) -> (Option<Outcome>, String) {
        let mut shown = Vec::new();
        let outcome = ask_outcome(&mut typed.as_bytes(), &mut shown, &EPISODE).unwrap();
        (outcome, String::from_utf8(shown).unwrap())
    }

    #[test]
    fn answers_are_read_and_anything_else_is_asked_again() {
        assert_eq!(answer("s\n").0, Some(Outcome::Success));
        assert_eq!(answer("Failure\n").0, Some(Outcome::Failure));
        assert_eq!(answer("\n").0, None, "Enter keeps it unknown");
        assert_eq!(answer("u\n").0, None);
        assert_eq!(answer("").0, None, "the end of the input keeps it unknown");
        let (outcome, shown) = answer("yes\n f \n");
        assert_eq!(outcome, Some(Outcome::Failure));
        assert!(shown.contains("fr3-1: the episode of seed 7 ended after 400 steps (horizon)"), "{shown}");
        assert!(shown.contains("`yes` is not an outcome"), "{shown}");
        let (outcome, shown) = answer("a\nb\nc\ns\n");
        assert_eq!(outcome, None, "three replies that are not answers");
        assert!(shown.contains("kept as unknown"), "{shown}");
    }

    #[test]
    fn only_episodes_without_a_verdict_that_nobody_stopped_are_asked_about() {
        assert!(wants_an_answer(Outcome::Unknown, true, "horizon: not labelled by the operator"));
        assert!(!wants_an_answer(Outcome::Unknown, true, "stopped: operator"));
        assert!(!wants_an_answer(Outcome::Unknown, false, "stopped by the operator"));
        assert!(!wants_an_answer(Outcome::Failure, true, "horizon"));
        assert!(!wants_an_answer(Outcome::Success, false, "success"));
    }
}
