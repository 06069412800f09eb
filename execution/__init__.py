"""The live map-and-plan loop, zenoh transport and robot adapters."""
