"""The inference server: REST and gRPC transports over one data plane, with per-vehicle temporal memory."""
