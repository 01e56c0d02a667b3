"""The MuJoCo two-robot simulator backend."""
