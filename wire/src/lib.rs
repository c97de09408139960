//! The wire format every process speaks: a validated `#[repr(C)]` header plus a
//! byte slice, and the transports that carry it (iceoryx2 zero-copy shared memory
//! on one machine, zenoh across machines). Filled by the communication issue.
