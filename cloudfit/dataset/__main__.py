"""``python -m cloudfit.dataset``: print the key tables of docs/dataset.md (``config_markdown``)."""

from cloudfit.dataset.config import config_markdown

if __name__ == "__main__":  # pragma: no cover
    print(config_markdown())
