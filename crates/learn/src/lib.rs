//! Learning on CrowdSim: lockstep rollouts and evaluation ([`eval`]), Stage 1 PPO and Stage 2
//! SPSA ([`train`]), the paper's protocol end to end ([`experiment`]), its figures ([`plot`]) and
//! atomic files ([`fsio`]). Blocking code: no async, SQL or HTTP (see `docs/ARCHITECTURE.md`).

pub mod eval;
pub mod experiment;
pub mod fsio;
pub mod plot;
pub mod train;
