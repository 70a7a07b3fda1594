"""sungate gateway, by layer: core (foundation), mcaplog, uplink, runtime, cli (top)."""
