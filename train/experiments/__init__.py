"""The paper's experiments on a trained model, and the pages and figures made from them.

- `evaluate`: the Table 1 / Table 2 columns (per-image scores, summaries, tables, JSON / CSV).
- `table1`: `hafmat eval`: a model's row and the priors' rows on a dataset split.
- `eval_figures`: `hafmat eval --figures`: per-sample CSV and truth / prediction / error sheets.
- `study`: `hafmat ablate`: Table 2, Full and the ablations trained and scored.
- `workers`: several `ablate` processes sharing one study (pinned workers, row claims).
- `convergence`: the study's convergence rule on a run's held-out PSNR.
- `fig5`: `hafmat fig5`: the MAFFM fusion weights and the per-component reading.
- `results`: `hafmat results`: docs/results.md from the committed study JSON.
- `plot`: `hafmat plot`: a run's loss terms and held-out PSNR against step.
"""
