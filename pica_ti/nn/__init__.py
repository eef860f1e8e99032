"""The cloth GNN only (HOOD-style, Eq. 16-17): the hierarchical graph, features, the network,
the neural stepper and its self-supervised training on the one energy."""
