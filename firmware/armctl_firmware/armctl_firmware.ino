/*
 * armctl firmware for the Arduino Uno (ATmega328P, 16 MHz): drives the 4 joint servos of the
 * arm from the timed targets (QUEUE_TARGETS, protocol v2) received over the USB serial port at
 * 115200 8N1: each servo frame plays the queued entry stamped with its frame number.
 *
 * Servo pins: joint 1 -> D3, joint 2 -> D5, joint 3 -> D6, joint 4 -> D9.
 *
 * Protocol (COBS frames, CRC-16/XMODEM, frame clock, e-stop, watchdog, a STATE every frame):
 * armctl_protocol.c, the queue armctl_queue.c, byte by byte in docs/serial-protocol.md. Servo pulses come from our own Timer1 driver
 * (armctl_servo.c); serial I/O from our own USART driver (armctl_uart.c), so do not use Serial,
 * delay() or millis() in this sketch: Timer0's interrupt is switched off to keep servo edges
 * clean, and the USART interrupts belong to armctl_uart.c.
 *
 * Build: open this folder in the Arduino IDE (board "Arduino Uno"), or `make -C firmware`.
 */
#include <Arduino.h>

#include "armctl_protocol.h"
#include "armctl_servo.h"
#include "armctl_uart.h"

#ifndef ARMCTL_BUILD_ID
#define ARMCTL_BUILD_ID "ide" /* the Makefile passes the git commit or the build date */
#endif

static_assert(SERVO_CHANNELS == ARMCTL_JOINTS, "one servo channel per joint");

static const uint8_t SERVO_PINS[SERVO_CHANNELS] = {3, 5, 6, 9};
static const uint32_t BAUD = 115200;

static armctl_device_t device;

static void send_bytes(void *ctx, const uint8_t *data, uint8_t len)
{
    (void)ctx;
    uart_write(data, len);
}

static void read_clock(void *ctx, uint32_t *frame, uint16_t *tick_us)
{
    (void)ctx;
    servo_clock(frame, tick_us);
}

/* Runs in the servo interrupt. */
static const uint16_t *latch_next_frame(void *ctx)
{
    return armctl_device_latch((armctl_device_t *)ctx);
}

void setup()
{
    TIMSK0 = 0; /* no millis() interrupt: it would jitter the servo edges */
    armctl_device_init(&device, ARMCTL_BUILD_ID, 0, send_bytes, read_clock, NULL);
    servo_init(SERVO_PINS, latch_next_frame, &device);
    uart_init(BAUD);
}

void loop()
{
    uint8_t byte;
    uint8_t lost;
    while (uart_read(&byte, &lost)) {
        if (lost != 0) {
            armctl_device_rx_lost(&device, lost);
        }
        armctl_device_rx_byte(&device, byte, servo_millis());
    }
    armctl_device_poll(&device, servo_millis());
}
