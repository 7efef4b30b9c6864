pub mod glb;
pub mod scenes;
pub mod stats;
pub mod validator;
