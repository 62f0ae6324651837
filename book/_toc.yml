# Table of contents: one page per paper section (notebooks/ are staged here by book_build).
format: jb-book
root: intro
parts:
  - caption: Getting started
    chapters:
      - file: notebooks/00_quickstart
  - caption: Method (paper Sec. 3)
    chapters:
      - file: notebooks/01_problem_and_data
      - file: notebooks/02_templates
      - file: notebooks/03_mutual_filtering
      - file: notebooks/04_pose_hypotheses_wae
  - caption: Evaluation (paper Sec. 4.1)
    chapters:
      - file: notebooks/04b_metrics
  - caption: Experiments (paper Sec. 4)
    chapters:
      - file: notebooks/05_table1_main_results
      - file: notebooks/06_table2_priors
      - file: notebooks/07_table3_features
      - file: notebooks/08_table4_templates
      - file: notebooks/09_table5_topk
      - file: notebooks/10_table6_selection
      - file: notebooks/11_figures
      - file: notebooks/12_qualitative
  - caption: Beyond the paper
    chapters:
      - file: notebooks/13_refinement
      - file: notebooks/14_your_own_object
  - caption: Back matter
    chapters:
      - file: notebooks/17_choices
      - file: bibliography
