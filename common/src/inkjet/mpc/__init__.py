"""Layer-to-layer controllers: open loop, centralized MPC and distributed MPC (paper §IV)."""
