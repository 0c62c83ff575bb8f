//! Controllers that fly the batched environments from the controller state the scenario
//! gives them ([`BatchEnv::controller_state`]: the plant state in Fig. 1's loop, x̃ in the
//! `observed` stress loop); a network policy also reads the noisy history.

pub mod mpc;
pub mod pd;

pub use mpc::FixedMpcController;
pub use pd::{PdController, PdGains, pd_input};

use crate::env::BatchEnv;
use crate::quadrotor::Input;

/// A feedback law over a batch of environments.
pub trait Controller {
    /// Short name, as on the command line.
    fn name(&self) -> &str;
    /// Writes the commanded input of every environment (`out.len() == env.n_envs()`);
    /// it must only read what the loop gives a controller: the controller state
    /// [`BatchEnv::controller_state`], the noisy history, the target and the obstacle.
    fn act(&mut self, env: &BatchEnv, out: &mut [Input]);
    /// A line about the controller's internals after a run (solver statistics), if any.
    fn summary(&self) -> Option<String> {
        None
    }
}

/// Open loop at the hover input u_h = [m g, 0, 0, 0]: shows what the plant does alone
/// (it drifts under disturbance and never moves toward the target).
#[derive(Clone, Copy, Debug, Default)]
pub struct HoverController;

impl Controller for HoverController {
    fn name(&self) -> &str {
        "hover"
    }

    fn act(&mut self, env: &BatchEnv, out: &mut [Input]) {
        out.fill(env.model().params.hover_input());
    }
}
