"""The experiments on the default Meta-World benchmark, one module per job:

cells       one trained-and-evaluated model (preset, seed, budget), resumable stage by stage
quickstart  `acot quickstart`: tiny pi0.5 against tiny ACoT on the same data and budget, with a report
ablate      `acot ablate`: the paper's ablation tables at small scale over seeds
pretrain    `acot pretrain`: the pretrained base the grids fine-tune from
grid        what a research grid is: its rows, cells and record keys (`acot grid finetune|reference|robustness`)
grid_run    running a grid (or reading its cells' records) and writing its report
records     the committed JSON record of each grid cell, and the checks that keep records from mixing
tables      the markdown tables and statistics the reports are made of
"""
