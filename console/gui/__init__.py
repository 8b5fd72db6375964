"""The console's widgets, built per browser (viser client GUI).

Every callback only checks the browser's rights and enqueues through ConsoleApp; nothing here touches the
robot or the model. Modules: widgets (ClientWidgets: one field per widget, and their layout), callbacks
(what each widget does), client (one browser's GUI put together), mode_panel (mode, role, who may press
what), status_panel (status, warnings, past runs), frame_view (the frames), passcode (the masked box).
"""
