"""The fusion models and what they are built from: the formula graphs (`graphs`), the GCN layer on
pre-normalised adjacencies (`gcn`, eq. 4), graph multiset pooling (`gmt`, eqs. 3, 5 and 6), KPR's network
(`kpr`: leaves carrying the auxiliary policies' action distributions, the state node, pooling per
formula, the parameter-free vote of `vote`, eq. 8), the state encoder (`vae`), the MLP-fusion
baseline (`mlp`) and the supervised fit of the fusion models (`train`: eq. 7 for KPR, cross-entropy for MLP fusion)."""
