"""`vf annotate`: a local web application for annotating one's own rollouts (docs/annotations.md).

`vfjax.annotate.tables` edits one episode's rows of the annotation tables and leaves every other
row as it was written; `vfjax.annotate.server` is the aiohttp application that serves the page
(`static/`, plain HTML, CSS and JavaScript, no build step), the datasets' own video files and the
tables. Of vfjax it imports only the formats layer, so `pip install vfjax[annotate]` runs it
without jax or torch.
"""
