"""The console's web front end: the viser app, the 3D scene, hand gizmos, the tab lease and one class
per panel, all over the console's facade (server.console.facade), never the bus."""
