"""Teleop: the inputs a held robot takes (bus devices, browser targets and nudges, command-file
replays) and which one drives it (sources.py), arm IK for the browser's hand gizmos and the
hand-held devices (gamepad, space mouse, leader arms) that publish as bus devices, and the
scripted people of the curriculum (the demonstrator, the Stage-3 corrector, the operator API
client that drives them)."""
