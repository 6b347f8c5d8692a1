//! Tracks: a flight's frames in time order, each frame's absolute answer fused with the motion measured
//! between frames by a particle filter, into a position, heading, height and error radius a frame.

pub mod filter;
pub mod motion;
