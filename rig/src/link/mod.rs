//! The vehicle's MAVLink links: the I/O-free codec and the UDP adapter that serves it
//! as PX4 SITL does.

pub mod codec;
pub mod udp;
