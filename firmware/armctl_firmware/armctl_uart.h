/*
 * Interrupt-driven USART0 driver with receive and transmit rings (replaces HardwareSerial so
 * that lost bytes can be counted). Bytes lost to a full receive ring or a hardware data overrun
 * are reported with the next byte that does arrive, so the protocol knows which frame they spoil.
 */
#ifndef ARMCTL_UART_H
#define ARMCTL_UART_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

void uart_init(uint32_t baud);

/* Take one received byte; *lost_before = bytes lost just before it (saturates at 255).
 * Returns 0 when nothing is waiting. */
uint8_t uart_read(uint8_t *byte, uint8_t *lost_before);

/* Queue bytes for sending, waiting for room in the transmit ring when it is full. */
void uart_write(const uint8_t *data, uint8_t len);

#ifdef __cplusplus
}
#endif

#endif
