"""Policy runtime, policy nodes, scripted partners and BC training: issue 5."""
