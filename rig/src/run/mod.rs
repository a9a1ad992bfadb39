//! Flights of the agent against the rig's world: the lockstep engine.

pub mod lockstep;
