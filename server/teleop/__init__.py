"""Teleop sources routed to the held robot (bus devices, browser gizmos, scripted replay): issue 3."""
