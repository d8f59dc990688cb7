//! Transports at the edge: adapters between the streaming core ([`crate::stream`]) and
//! the outside. iceoryx2 (live views from a trainer in, the partial mesh out), MCAP
//! (recordings replayed in, view recordings and mesh logs out), and the protobuf
//! messages both carry, built from the `.proto` files in `schemas/`.

pub mod ipc;
pub mod mcap_io;
pub mod mcap_read;
pub mod messages;
pub mod proto;
