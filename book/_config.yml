# Jupyter Book 1.x (Sphinx + MyST-NB): builds offline. Entry point: `make book`
# (python -m geo6dpose.report.book_build), which stages notebooks/*.md next to this file,
# executes every notebook and treats every Sphinx warning as an error.
title: "Geo6DPose, executable"
author: "geo6dpose contributors"
copyright: "2025"
only_build_toc_files: true
exclude_patterns: ["_build", "**.ipynb_checkpoints", "jupyter_execute"]

execute:
  execute_notebooks: force     # every notebook runs on every build: numbers are always fresh
  timeout: 1800                # per cell (s); a cold template cache makes some cells long
  allow_errors: false          # an exception in any cell fails the build
  stderr_output: remove        # progress bars and library logs are not part of the pages

parse:
  myst_enable_extensions: [amsmath, dollarmath, colon_fence, deflist]

bibtex_bibfiles:
  - references.bib

# Offline reading (book/_build/html opened from a USB stick, no network): every script and style
# a page loads is inside the build folder (tests/test_book_offline.py checks it, in a browser too).
sphinx:
  config:
    # Jupyter Book's default extensions, less sphinx_thebe (its inline script points at thebe on
    # unpkg.com; launch_buttons.thebe is off anyway), plus bibtex and the bundled MathJax.
    extensions:
      - sphinx_togglebutton
      - sphinx_copybutton
      - myst_nb
      - jupyter_book
      - sphinx_comments
      - sphinx_external_toc
      - sphinx.ext.intersphinx
      - sphinx_design
      - sphinx_book_theme
      - sphinxcontrib.bibtex
      - sphinx.ext.mathjax
      - sphinx-mathjax-offline        # MathJax 3.2.2 copied to _static/mathjax; sets mathjax_path itself
    nb_ipywidgets_js: {}              # no require.js / widget manager from CDNs (progress-bar widgets stay blank)
    bibtex_reference_style: author_year
    bibtex_default_style: plain
    numfig: true
    numfig_secnum_depth: 0
    math_numfig: true
    suppress_warnings: ["mystnb.unknown_mime_type"]
    nb_merge_streams: true
    nb_render_markdown_format: myst   # Markdown outputs (tables) rendered as MyST
    nb_execution_raise_on_error: true
    html_show_copyright: false
    html_last_updated_fmt: ""

html:
  use_repository_button: false
  use_issues_button: false
  use_edit_page_button: false
  home_page_in_navbar: true

launch_buttons:
  notebook_interface: classic
  binderhub_url: ""
  colab_url: ""
  thebe: false

latex:
  latex_documents:
    targetname: geo6dpose.tex
