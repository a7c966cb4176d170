"""The experiments: runs of the whole chain built from the library's commands.

    demo          `worldpilot demo`: collect, WAM, priors, train, evaluate, one table (make demo)
    study         `worldpilot study`: the paper's tables as a resumable grid of (preset, seed) cells
    study_report, study_plots, study_export   the study's tables, figures and the committed results
"""
