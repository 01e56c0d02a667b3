"""viser panels: one class per panel, each a view over the console core: issue 3."""
