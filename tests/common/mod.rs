pub mod cli;
pub mod glb;
pub mod gpu;
pub mod hostile;
pub mod python;
pub mod scenes;
pub mod stats;
pub mod validator;
