"""The robot bus protocol: the 17-dim layout, messages and their checks, topics, codec, sessions, the
stage rules, refusal codes and the operator API's client. A leaf: imports nothing else of the project."""
