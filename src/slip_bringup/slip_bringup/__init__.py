"""Launch files, parameter YAML and the recorder/replay nodes of slip-stack."""
