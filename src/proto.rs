//! The wire protocol that the server speaks and its clients in this package call: the gRPC code
//! generated from `proto/` (servers and clients) and the names both sides read.

pub mod unidwm {
    tonic::include_proto!("unidwm.v1");
}

pub mod inference {
    tonic::include_proto!("inference");
}

/// The API key's header over HTTP, and its metadata key over gRPC.
pub const API_KEY_HEADER: &str = "x-api-key";
