"""``rig image``: build and inspect the firmware app images a bench flashes (rig.firmware_image).

``rig image build --sdkconfig FILE -o app.bin`` writes the app image of the firmware built
with those options; ``rig image info app.bin`` checks one as the ROM bootloader would.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import click

from rig.errors import UserError

if TYPE_CHECKING:
    from rig.firmware_image import AppImage


@click.group("image")
def image() -> None:
    """Firmware app images (the esptool ESP32-S3 format) for the emulator and a bench."""


@image.command("build")
@click.option("--sdkconfig", type=click.Path(dir_okay=False, path_type=Path),
              help="Firmware options (CONFIG_ROBOT_*=...), checked against firmware_ref/Kconfig "
                   "(default: the shipped options, the production image).")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Where to write the image (flash it at the app partition, 0x10000).")
def build(sdkconfig: Path | None, output: Path) -> None:
    """Write the app image of the firmware built with --sdkconfig's options."""
    from rig.firmware_image import build_app_image, config_from_options, parse_app_image
    from rig.sdkconfig import load_options

    data = build_app_image(config_from_options(load_options(sdkconfig)))
    write_image_file(output, data)
    click.echo(f"wrote {output}: {parse_app_image(data).describe()}")


@image.command("info")
@click.argument("path", type=click.Path(dir_okay=False, path_type=Path))
def info(path: Path) -> None:
    """Check an app image (header, checksum, SHA-256, app descriptor) and print its options."""
    app = checked(path)
    click.echo(app.describe())
    click.echo(app.sdkconfig, nl=False)


def checked(path: Path) -> AppImage:
    """The image file parsed; a bad one is a one-line error naming the file."""
    from rig.firmware_image import ImageError, parse_app_image

    try:
        return parse_app_image(read_image_file(path))
    except ImageError as exc:
        raise ImageError(f"{path}: {exc}") from None


def read_image_file(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        raise UserError(f"cannot read app image {path}: {exc.strerror or exc}") from None


def write_image_file(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file, so a failed write leaves nothing
    half-written under the name."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise UserError(f"cannot write app image {path}: {exc.strerror or exc}") from None
