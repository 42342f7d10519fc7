"""Re-scoring of runs and of other methods' outputs: UMD weighted F-measure, AGD20K KLD/SIM/NSS.

Modules: `wfb` and `saliency` hold the metrics, `umd` and `agd20k` the datasets' protocols, `inputs`
turns records or a predictions folder into work units, `corpus` scores them on all cores, `aggregate`,
`report` and `chart` present the result, `baselines` holds the paper's numbers, `cli` is `oval score`.
"""
