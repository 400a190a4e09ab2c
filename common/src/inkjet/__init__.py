"""inkjet-dmpc: closed-loop ink-jet 3D printing by distributed MPC."""
