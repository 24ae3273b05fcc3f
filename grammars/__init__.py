"""The Lark grammar of the .kpr language, shipped as package data (`kpr.lark`)."""
