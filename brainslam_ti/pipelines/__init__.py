"""The commands end to end: decode, map, novel maze. Each takes a Session and configs."""
