# The documentation site (`make docs`, docs/testing.md): the pages of docs/ as the guide and an API
# reference generated from the docstrings (mkdocstrings + griffe). `mkdocs build --strict` fails on
# every warning: a broken link or anchor, an unresolvable cross-reference, a docstring griffe cannot
# parse, a page of docs/ left out of the nav.
site_name: spintrack
site_description: Attitude and orbit of a spinning spacecraft from sensor transit times
docs_dir: docs
site_dir: build/site
theme:
  name: readthedocs
  highlightjs: false
  locale: en

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

hooks:
  - tools/mkdocs_hooks.py

markdown_extensions:
  - toc:
      permalink: true
      # GitHub's anchors (lower case, punctuation dropped, one hyphen per space), so that a link to a
      # section works alike on the site and in the repository's own view of docs/
      slugify: !!python/object/apply:pymdownx.slugs.slugify {kwds: {case: lower}}
  - tables
  - fenced_code
  - admonition

plugins:
  - search
  - autorefs:
      resolve_closest: true
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [build/docs-src]
          load_external_modules: false
          options:
            docstring_style: sphinx
            extensions:
              - tools/griffe_roles.py:SphinxRoles
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
            show_signature_annotations: true
            separate_signature: true
            show_if_no_docstring: true

nav:
  - Home: index.md
  - Guide:
      - architecture.md
      - model.md
      - formats.md
      - identify.md
      - batch.md
      - sequential.md
      - orbit.md
      - moore.md
      - explorer11.md
      - moore-lsq.md
      - sun-earth-filter.md
      - probe-navigation.md
      - moon-position.md
      - orbit-filter.md
      - api.md
      - guide.md
      - cli.md
      - cli-reference.md
      - campaigns.md
      - testing.md
      - performance.md
  - API reference:
      - reference/spintrack.md
      - reference/spintrack.models.md
      - reference/spintrack.models.orbit.md
      - reference/spintrack.models.sensors.md
      - reference/spintrack.filters.md
      - reference/spintrack.filters.io.md
      - reference/spintrack.filters.estimation.md
      - reference/spintrack.filters.identify.md
      - reference/spintrack.filters.scanner.md
      - reference/spintrack.filters.explorer.md
      - reference/spintrack.filters.navigation.md
      - reference/spintrack.filters.report.md
      - reference/spintrack.filters.campaign.md
      - reference/spintrack.filters.cli.md
      - reference/spintrack.data.md
