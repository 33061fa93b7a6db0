"""Models: presets (architecture + size per name), every source of weights (shipped
students, official imports, training workdirs) and the registry that turns a name into
a network and its variables (`registry.resolve`)."""
