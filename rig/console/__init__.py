"""The Textual bench console (`rig console`): model, link worker, panels, dialogs, app.

Nothing outside rig.commands.console imports it; it never imports provisioning at load time.
"""
