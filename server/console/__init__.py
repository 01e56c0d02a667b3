"""The console: its core (who holds which robot, each tick's commands) and the rules it is made of,
the bus node, the Zenoh operator API, and the facade a web front end is handed."""
