"""Launch files, parameter YAML, the reference node and the recorder for the h2df node graph."""
