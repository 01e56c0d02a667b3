"""The robot bus protocol: messages, topics, codec, sessions. A leaf: imports nothing else of the project."""
