/* Print, as JSON, the offsets and sizes of ImageStreamIO's structures as the real ImageStruct.h
 * lays them out, for tests/test_isio.py to compare with streams/isio_layout.py.
 * Build: cc -o isio_offsets isio_offsets.c -I INCDIR */
#define _GNU_SOURCE
#include <stddef.h>
#include <stdio.h>
#include <time.h> /* first, as in ImageStreamIO.c: then CLOCK_ISIO is CLOCK_TAI */

#include "ImageStreamIO.h"

#define MD(f) printf("\"MD_%s\": %zu, ", #f, offsetof(IMAGE_METADATA, f))
#define TR(k, f) printf("\"TRACE_%s\": %zu, ", k, offsetof(STREAM_PROC_TRACE, f))

int main(void) {
    printf("{");
    MD(version); MD(name); MD(naxis); MD(size); MD(nelement); MD(datatype); MD(imagetype);
    MD(creationtime); MD(lastaccesstime); MD(atime); MD(writetime); MD(shared); MD(inode);
    MD(location); MD(status); MD(flag); MD(logflag); MD(sem); MD(cnt0); MD(cnt1); MD(cnt2);
    MD(write); MD(CBsize); MD(CBindex); MD(CBcycle); MD(imdatamemsize);
    printf("\"MD_CREATORPID\": %zu, \"MD_OWNERPID\": %zu, \"MD_NBPROCTRACE\": %zu, \"MD_NBKW\": %zu, ",
           offsetof(IMAGE_METADATA, creatorPID), offsetof(IMAGE_METADATA, ownerPID),
           offsetof(IMAGE_METADATA, NBproctrace), offsetof(IMAGE_METADATA, NBkw));
    TR("PID", procwrite_PID); TR("INODE", trigger_inode); TR("PROCSTART", ts_procstart);
    TR("UPDATE", ts_streamupdate); TR("TRIGSEM", trigsemindex); TR("CNT0", cnt0);
    printf("\"KW_TYPE\": %zu, \"KW_VALUE\": %zu, \"KW_CNT\": %zu, \"KW_COMMENT\": %zu, ", offsetof(IMAGE_KEYWORD, type),
           offsetof(IMAGE_KEYWORD, value), offsetof(IMAGE_KEYWORD, cnt), offsetof(IMAGE_KEYWORD, comment));
    printf("\"KW_NAME_BYTES\": %d, \"KW_COMMENT_BYTES\": %d, ", KEYWORD_MAX_STRING, KEYWORD_MAX_COMMENT);
    printf("\"MD_BYTES\": %zu, \"KW_BYTES\": %zu, \"SEM_BYTES\": %zu, \"TRACE_BYTES\": %zu, \"CBMD_BYTES\": %zu, ",
           sizeof(IMAGE_METADATA), sizeof(IMAGE_KEYWORD), sizeof(sem_t), sizeof(STREAM_PROC_TRACE),
           sizeof(CBFRAMEMD));
    printf("\"NB_SEM\": %d, \"NB_PROCTRACE\": %d, \"SEM_MAXVAL\": %d, \"MATH_DATA\": %d, \"CIRCULAR_BUFFER\": %d, "
           "\"ZAXIS_TEMPORAL\": %d, \"NAME_BYTES\": %d, \"VERSION\": \"%s\", \"SEM_STATUS_CONNECTED\": %d, \"CLOCK_TAI\": %d}\n",
           IMAGE_NB_SEMAPHORE, IMAGE_NB_PROCTRACE, SEMAPHORE_MAXVAL, MATH_DATA, CIRCULAR_BUFFER, ZAXIS_TEMPORAL,
           STRINGMAXLEN_IMAGE_NAME, IMAGESTRUCT_VERSION, IMAGE_SEMAPHORE_STATUS_CONNECTED, (int)CLOCK_ISIO);
    return 0;
}
