"""Figures. Plot functions take ``ax=``, return their handles, and never compute."""
