"""The passcode box, shown as dots while it is typed."""

from __future__ import annotations


def passcode_mask_css(handle) -> str:
    """A style rule that shows the passcode box's characters as dots.

    viser 1.1.1's text input has no password mode (`add_text` takes label, value, multiline, disabled,
    visible, hint, order) and renders a plain `<input>` whose label points at the element's id (`for=`);
    an HTML element's content is inserted as is, so a `<style>` there reaches that one input:
    `-webkit-text-security` masks it in Chromium, Safari and Firefox (114+), `:has` finds it by its label.
    The value still travels to the console over the websocket as typed (as any form field would).
    """
    uuid = str(handle._impl.uuid)  # noqa: SLF001 - the element id viser gives the label's `for`
    if not all(c.isalnum() or c == "-" for c in uuid):
        raise ValueError(f"unexpected viser element id {uuid!r}")
    return (f'<style>div:has(> div > p > label[for="{uuid}"]) input '
            "{ -webkit-text-security: disc; text-security: disc; }</style>")
