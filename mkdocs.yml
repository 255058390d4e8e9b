# The documentation site: `make docs` serves it, `make test` builds it with
# --strict into site/ (git-ignored), so a broken link or API reference fails CI.
# The build needs no network: KaTeX is vendored in docs/_static/katex/ and the
# theme's web fonts are off.
site_name: phongfit
site_description: Differentiable Phong rendering (Gouraud, Phong, flat) in JAX, checked against GLSL, with material fitting
docs_dir: docs
site_dir: site
watch: [phongfit, _phongfit_pytestplugin.py]  # `make docs` reloads on docstring changes
strict: true

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  font: false  # system fonts: no request to a font service
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.suggest
  palette:
    - scheme: default
      primary: white
      accent: amber
      toggle:
        icon: material/weather-night
        name: Dark mode
    - scheme: slate
      primary: black
      accent: amber
      toggle:
        icon: material/weather-sunny
        name: Light mode

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: "¤"
      toc_depth: 3
  - pymdownx.arithmatex:  # $...$ and $$...$$, typeset by KaTeX in the browser
      generic: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences

extra_javascript:
  - _static/katex/katex.min.js
  - _static/katex/contrib/auto-render.min.js
  - _static/katex.js
extra_css:
  - _static/katex/katex.min.css
  - _static/custom.css

plugins:
  - search
  - autorefs
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            # Docstrings are Markdown with **Arguments:** / **Returns:** lists
            # (equinox's style), so they are not parsed into sections.
            docstring_style: null
            show_root_heading: true
            show_root_full_path: true
            show_root_members_full_path: false
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            heading_level: 3
            members_order: source
            show_source: false
            show_bases: true
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: true
            show_if_no_docstring: false
            merge_init_into_class: true
            filters: ["!^_"]

nav:
  - Overview: index.md
  - Conventions: conventions.md
  - Architecture: architecture.md
  - Scene file: scene_format.md
  - Textures: textures.md
  - Command line: cli.md
  - Tutorials:
      - The seed's figures: tutorials/seed_figures.md
      - Fitting a Mitsuba render: tutorials/fit_mitsuba.md
      - Fitting photographs: tutorials/photographs.md
      - Your own gradient checks: tutorials/gradient_check.md
  - Results:
      - Validation against GLSL: validation.md
      - The seed's figures, both renderers: seed_figures.md
      - Performance: performance.md
      - Time to answer: latency.md
      - Fitting: fitting.md
      - Fitting photographs: photos.md
      - Numerical stability: stability.md
      - Many fits: scale.md
      - Mitsuba bridge: mitsuba.md
  - API reference:
      - Scenes: api/scene.md
      - Errors: api/errors.md
      - Rendering: api/render.md
      - Fitting (phongfit.fit): api/fit.md
      - Many fits (phongfit.batch): api/batch.md
      - Files (phongfit.io): api/io.md
      - Datasets (phongfit.datasets): api/datasets.md
      - Photometric stereo (phongfit.photometric): api/photometric.md
      - GLSL reference (phongfit.gl): api/gl.md
      - Mitsuba (phongfit.mitsuba): api/mitsuba.md
      - Testing (phongfit.testing): api/testing.md
